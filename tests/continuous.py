"""Helpers shared by the SAC and DDPG/TD3 tests."""

from __future__ import annotations

import numpy as np

from rlteach.agents import sac


def tiny(module, tmp_path, **overrides):
    """A Pendulum config of ``module`` (``sac`` or ``ddpg``) that trains a
    few hundred steps in seconds."""
    values = dict(
        total_steps=300,
        learning_starts=100,
        batch_size=16,
        buffer_size=1_000,
        hidden=(32, 32),
        max_episode_steps=50,
        eval_every_episodes=2,
        eval_episodes=1,
        progress=False,
        threads=1,
        run_dir=str(tmp_path / "run"),
    )
    values.update(overrides)
    return module.make_config("pendulum", **values)


def filled_replay(cfg, obs_dim=3, act_dim=1, n=200, seed=0):
    """A replay of ``n`` random transitions, an episode end every 50."""
    rng = np.random.default_rng(seed)
    replay = sac.make_replay(cfg, obs_dim, act_dim)
    obs = rng.normal(size=obs_dim).astype(np.float32)
    for i in range(n):
        nxt = rng.normal(size=obs_dim).astype(np.float32)
        act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        replay.add(obs, act, float(rng.normal()), nxt, False, i % 50 == 49)
        obs = nxt
    return replay


def params(module):
    """Detached copies of a module's parameters."""
    return [p.detach().clone() for p in module.parameters()]
