"""Agents, replays and batches built the way ``train`` builds them.

The floor benchmark times gradient steps and loop parts apart from a
run; these helpers make the same objects a run of the preset makes, and
fill the replay with uniform-random env steps so that batches hold real
observations.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from benchmarks import common, loops

POOL = 16  # batches a floor measurement cycles through


@dataclasses.dataclass
class Setup:
    """One agent with its env, replay and a fixed batch."""

    agent: Any
    env: Any
    replay: Any
    batches: list
    obs: np.ndarray
    prioritized: bool = False
    _next: int = 0

    @property
    def batch(self) -> Any:
        return self.batches[0]

    def update(self) -> Any:
        """One gradient step on the next batch of the pool (batches drawn
        once, before any timing: no replay work inside the step)."""
        self._next = (self._next + 1) % len(self.batches)
        return self.agent.update(self.batches[self._next])


def sac_setup(fill: int, seed: int = 0, **overrides: Any) -> Setup:
    """The seed preset's SACAgent on Hopper-v5, ``fill`` random steps."""
    from rlteach.agents import sac

    with common.scratch_dir() as tmp:
        cfg = loops.sac_config(
            loops.LoopSize(fill, 0, 0), seed, torch.get_num_threads(), str(tmp)
        )
    cfg = dataclasses.replace(cfg, buffer_size=max(fill, 1000), **overrides)
    env, eval_env = sac.make_env_pair(cfg, "SAC")
    eval_env.close()
    space = env.action_space
    torch.manual_seed(seed)
    agent = sac.SACAgent(
        cfg, env.observation_space.shape[0], space.shape[0], space.low,
        space.high,
    )  # fmt: skip
    replay = sac.make_replay(cfg, agent.obs_dim, agent.act_dim)
    obs = _fill(env, replay, fill, agent.random_action, agent.to_env, seed)
    batches = [replay.sample(cfg.batch_size) for _ in range(POOL)]
    return Setup(agent, env, replay, batches, obs)


def dqn_setup(
    variant: str, fill: int, seed: int = 0, **overrides: Any
) -> Setup:
    """The Pong preset's DQNAgent (``variant``), ``fill`` random steps."""
    from rlteach.agents import dqn
    from rlteach.envs import make_env

    with common.scratch_dir() as tmp:
        cfg = loops.dqn_config(
            loops.LoopSize(fill, 0, 0), variant, seed, 1, str(tmp)
        )
    cfg = dataclasses.replace(cfg, buffer_size=max(fill, 1000), **overrides)
    env = make_env(cfg.env_id, seed=seed)
    torch.manual_seed(seed)
    agent = dqn.DQNAgent(
        cfg, env.observation_space.shape, int(env.action_space.n)
    )
    replay = dqn.make_replay(cfg, env.observation_space, atari=True)
    rng = np.random.default_rng(seed)
    obs = _fill(
        env,
        replay,
        fill,
        lambda: int(rng.integers(agent.n_actions)),
        lambda a: a,
        seed,
    )
    batches = [
        replay.sample(cfg.batch_size, fill)
        if cfg.prioritized
        else replay.sample(cfg.batch_size)
        for _ in range(POOL)
    ]
    return Setup(agent, env, replay, batches, obs, cfg.prioritized)


def _fill(env, replay, steps, random_action, to_env, seed) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action = random_action()
        nxt, reward, term, trunc, _ = env.step(to_env(action))
        replay.add(obs, action, float(reward), nxt, term, trunc)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    return obs
