"""Evaluation: full episodes with the agent's greedy (or mean) action.

An evaluation episode ends when the game does, or is *cut*: by the env's
time limit (``truncated``) or by ``max_steps``. A policy that stalls (a
greedy Breakout agent that never presses FIRE after a lost life) would
otherwise play for the whole time limit; :class:`Evaluation` counts the
cut episodes so that the training log can say so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium.spaces import Discrete

from rlteach.errors import require


@dataclasses.dataclass
class Evaluation:
    """What :func:`evaluate_episodes` played: one entry per episode."""

    returns: list[float]
    lengths: list[int]
    cut: list[bool]
    """True where the episode was cut (time limit or ``max_steps``)
    rather than ended by the game."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def n_cut(self) -> int:
        return int(sum(self.cut))


def evaluate_episodes(
    env: gym.Env,
    act_fn: Callable[[np.ndarray], object],
    episodes: int,
    seed: int,
    max_steps: int | None = None,
    epsilon: float = 0.0,
    rng: np.random.Generator | None = None,
) -> Evaluation:
    r"""Run ``episodes`` episodes; return their returns, lengths and cuts.

    ``env`` must be an evaluation env: unclipped reward, full games (for
    Atari, no end-of-life episodes). Episode ``i`` is reset with seed
    ``seed + i``, so two evaluations of the same policy agree. With
    ``epsilon > 0`` (discrete actions only) each step takes a uniformly
    random action with probability :math:`\epsilon` instead of
    ``act_fn(obs)`` (Nature DQN evaluates with 0.05, Dopamine and Rainbow
    with 0.001); the coins come from ``rng`` (default: a generator derived
    from ``seed``).
    """
    require(0.0 <= epsilon <= 1.0, f"epsilon must be in [0, 1], got {epsilon}")
    require(
        max_steps is None or max_steps >= 1,
        f"max_steps must be None or >= 1, got {max_steps}",
    )
    n_actions = 0
    if epsilon > 0:
        space = env.action_space
        require(
            isinstance(space, Discrete),
            f"an evaluation epsilon needs discrete actions; this env has "
            f"{space}",
        )
        n_actions = int(space.n)
        if rng is None:
            rng = np.random.default_rng(
                np.random.SeedSequence(seed, spawn_key=(1,))
            )
    result = Evaluation([], [], [])
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, steps = 0.0, 0
        terminated = truncated = False
        while not (terminated or truncated):
            if n_actions and rng.random() < epsilon:
                action = int(rng.integers(n_actions))
            else:
                action = act_fn(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                truncated = True
        result.returns.append(total)
        result.lengths.append(steps)
        result.cut.append(bool(truncated and not terminated))
    return result


def evaluate(
    env: gym.Env,
    act_fn: Callable[[np.ndarray], object],
    episodes: int,
    seed: int,
    max_steps: int | None = None,
    epsilon: float = 0.0,
) -> tuple[float, float, list[float]]:
    """:func:`evaluate_episodes`, as (mean, std, returns)."""
    out = evaluate_episodes(env, act_fn, episodes, seed, max_steps, epsilon)
    return out.mean, out.std, out.returns
