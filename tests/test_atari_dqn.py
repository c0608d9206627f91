"""A short Pong run: the full Atari pipeline with every extension on."""

import numpy as np
import pytest

from rlteach.agents import dqn, load_agent
from rlteach.training.run import read_log


@pytest.mark.slow
def test_pong_rainbow_runs_the_full_pipeline(tmp_path):
    cfg = dqn.make_config(
        "pong",
        "rainbow",
        total_steps=1_000,
        learning_starts=500,
        buffer_size=2_000,
        train_freq=4,
        eval_every=1_000,
        eval_episodes=1,
        eval_max_steps=300,
        progress=False,
        run_dir=str(tmp_path / "pong"),
    )
    assert cfg.double and cfg.dueling and cfg.noisy and cfg.prioritized
    assert cfg.distributional and cfg.n_step == 3
    record = dqn.train(cfg)
    assert record.steps == 1_000
    rows = read_log(record.run_dir / "log.csv")
    losses = [float(r["loss"]) for r in rows if r["loss"]]
    assert losses and np.isfinite(losses).all()
    betas = [float(r["beta"]) for r in rows if r["beta"]]
    assert betas and 0.4 <= min(betas) <= max(betas) <= 1.0
    agent = load_agent(record.run_dir)
    obs = np.zeros((4, 84, 84), dtype=np.uint8)
    q = agent.q_values(obs)
    assert q.shape == (6,) and np.isfinite(q).all()
    # C51 values stay on the support.
    assert -10.0 <= q.min() <= q.max() <= 10.0
