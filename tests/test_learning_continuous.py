"""Learning tests: SAC, DDPG and TD3 solve Pendulum-v1 with a fixed seed.

Each runs the library's ``pendulum`` preset (apart from the run folder, a
single torch thread and ``stop_return``) and asserts that an evaluation
(10 deterministic episodes, every 10 training episodes, the seed's
protocol) averages at least -250 within the preset's step budget, which is
the issue's: 15,000 steps for SAC with a learned temperature, 20,000 for
DDPG and TD3. The run stops at the first evaluation that gets there. A
random policy scores about -1,200; a solved swing-up about -150.

These take a few minutes each on one CPU core (``pytest -m slow``).
"""

from __future__ import annotations

import time

import pytest

from rlteach.agents import ddpg, sac

THRESHOLD = -250.0


def _check(record, budget: int, started: float) -> None:
    minutes = (time.perf_counter() - started) / 60
    curve = ", ".join(
        f"{s}:{m:.0f}"
        for s, m in zip(record.eval_steps, record.eval_means, strict=True)
    )
    print(f"{record.algo}: {minutes:.1f} min; eval curve {curve}")
    assert record.steps <= budget
    assert record.eval_steps[-1] == record.steps
    assert record.last_eval >= THRESHOLD, curve
    assert (record.run_dir / "checkpoints" / "final.pt").exists()


@pytest.mark.slow
def test_sac_learned_alpha_solves_pendulum(tmp_path):
    cfg = sac.make_config(
        "pendulum",
        seed=0,
        progress=False,
        threads=1,
        stop_return=THRESHOLD,
        run_dir=str(tmp_path / "sac"),
    )
    assert cfg.alpha == "auto" and cfg.total_steps == 15_000
    started = time.perf_counter()
    record = sac.train(cfg)
    _check(record, 15_000, started)
    # the temperature was learned: it left its initial value of 1
    assert record.agent.alpha.item() < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ddpg", "td3"])
def test_ddpg_and_td3_solve_pendulum(tmp_path, algo):
    cfg = ddpg.make_config(
        "pendulum",
        algo=algo,
        seed=0,
        progress=False,
        threads=1,
        stop_return=THRESHOLD,
        run_dir=str(tmp_path / algo),
    )
    assert cfg.total_steps == 20_000
    started = time.perf_counter()
    record = ddpg.train(cfg)
    _check(record, 20_000, started)
