"""Evaluation: full episodes with the agent's greedy (or mean) action."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np


def evaluate(
    env: gym.Env,
    act_fn: Callable[[np.ndarray], object],
    episodes: int,
    seed: int,
    max_steps: int | None = None,
) -> tuple[float, float, list[float]]:
    """Run ``episodes`` full episodes and return (mean, std, returns).

    ``env`` must be an evaluation env: unclipped reward, full games (for
    Atari, no end-of-life episodes). Episode ``i`` is reset with seed
    ``seed + i``, so two evaluations of the same policy agree.
    """
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act_fn(obs))
            total += float(reward)
            steps += 1
            done = terminated or truncated
            if max_steps is not None and steps >= max_steps:
                break
        returns.append(total)
    arr = np.asarray(returns, dtype=np.float64)
    return float(arr.mean()), float(arr.std()), returns
