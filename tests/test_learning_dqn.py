"""Learning tests: fixed seeds, thresholds a broken agent cannot reach."""

import numpy as np
import pytest

from rlteach.agents import dqn
from rlteach.training.run import read_log


@pytest.mark.slow
def test_dqn_solves_cartpole_within_50k_steps(tmp_path):
    # A random policy averages about 22 on CartPole-v1; 475 of 500 needs
    # a policy that balances the pole almost every time.
    cfg = dqn.make_config(
        "cartpole",
        seed=0,
        progress=False,
        run_dir=str(tmp_path / "run"),
        stop_return=475.0,
    )
    assert cfg.total_steps == 50_000
    record = dqn.train(cfg)
    assert max(record.eval_means) >= 475, record.eval_means
    assert record.steps <= 50_000
    rows = read_log(record.run_dir / "log.csv")
    evals = [float(r["eval_mean"]) for r in rows if r["eval_mean"]]
    assert evals == record.eval_means
    assert np.isfinite(evals).all()
