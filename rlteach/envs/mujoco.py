r"""MuJoCo (and other continuous-control) environments, actions in [-1, 1].

Every continuous-control agent in the book (SAC, DDPG, TD3) squashes its
action with tanh, so it acts in :math:`[-1, 1]^D`. :func:`rescale_actions`
maps that cube linearly onto the env's own bounds with gymnasium's
``RescaleAction``, :math:`a_{env} = low + (a + 1)(high - low)/2`; the
agent never sees the native bounds. Hopper, Ant and HalfCheetah already
act in [-1, 1] and are left unwrapped; Humanoid ([-0.4, 0.4]) or
InvertedPendulum ([-3, 3]) are rescaled.

``import rlteach`` sets ``MUJOCO_GL=egl`` (unless set) before anything
imports mujoco, so ``render_mode="rgb_array"`` works without a display.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.spaces import Box
from gymnasium.wrappers import RescaleAction

from rlteach.errors import RLTeachError

MUJOCO_ENTRY_PREFIX = "gymnasium.envs.mujoco"


def is_mujoco(env_id: str) -> bool:
    """True if ``env_id`` is one of gymnasium's MuJoCo environments."""
    spec = gym.registry.get(env_id)
    return (
        spec is not None
        and isinstance(spec.entry_point, str)
        and spec.entry_point.startswith(MUJOCO_ENTRY_PREFIX)
    )


def rescale_actions(env: gym.Env) -> gym.Env:
    r"""Let the agent act in [-1, 1] on any finite ``Box`` action space.

    Returns ``env`` itself when its action space is not a finite Box or is
    already [-1, 1]; otherwise ``RescaleAction(env, -1, 1)``.
    """
    space = env.action_space
    if not isinstance(space, Box) or not space.is_bounded("both"):
        return env
    if np.all(space.low == -1.0) and np.all(space.high == 1.0):
        return env
    one = np.ones(space.shape, dtype=space.dtype)
    return RescaleAction(env, -one, one)


def make_mujoco(
    env_id: str,
    seed: int | None = None,
    render_mode: str | None = None,
    width: int = 480,
    height: int = 480,
    **kwargs: Any,
) -> gym.Env:
    r"""Make a MuJoCo env (``Hopper-v5``, ``Ant-v5``, ...) acting in [-1, 1].

    Parameters
    ----------
    env_id : str
        A gymnasium MuJoCo id (the maintained ``-v5`` versions).
    seed : int, optional
        Seeds the first reset and the action space.
    render_mode : {"rgb_array", "human", "depth_array"}, optional
    width, height : int
        Size of rendered frames.
    **kwargs
        Passed to ``gymnasium.make`` (``max_episode_steps``, env options
        such as ``ctrl_cost_weight``).

    Returns
    -------
    gymnasium.Env
        Actions in [-1, 1] (see :func:`rescale_actions`).
    """
    if not is_mujoco(env_id):
        raise RLTeachError(
            f"{env_id!r} is not a MuJoCo environment id; use e.g. Hopper-v5"
        )
    if kwargs.get("max_episode_steps", 0) is None:
        kwargs.pop("max_episode_steps")
    env = gym.make(
        env_id, render_mode=render_mode, width=width, height=height, **kwargs
    )
    env = rescale_actions(env)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
