r"""One entry point for every environment the book uses, with clear errors.

:func:`make_env` sends Atari ids to :func:`~rlteach.envs.atari.make_atari`
(the seed's wrappers), MuJoCo ids to
:func:`~rlteach.envs.mujoco.make_mujoco` (actions in [-1, 1]) and anything
else registered with gymnasium (classic control, toy text) to
``gymnasium.make``. Mistakes get one message that says what to do: an
unknown id lists close matches, a retired MuJoCo version names the one to
use, and :func:`check_discrete` / :func:`check_box` tell an agent's user
which algorithms fit the env's action space.
"""

from __future__ import annotations

import difflib
import re
from typing import Any

import gymnasium as gym
from gymnasium.spaces import Box, Discrete

from rlteach.envs.atari import is_ale_id, make_atari
from rlteach.envs.mujoco import is_mujoco, make_mujoco, rescale_actions
from rlteach.errors import RLTeachError

CONTINUOUS_ALGOS = "sac, ddpg or td3"
DISCRETE_ALGOS = "dqn (or one of its variants)"


def is_atari(env_id: str) -> bool:
    """True for ALE ids (``*NoFrameskip-v4``, ``ALE/*-v5``, ...)."""
    return is_ale_id(env_id)


def close_matches(env_id: str, n: int = 3) -> list[str]:
    """Registered ids closest to ``env_id`` (case-insensitive difflib)."""
    by_lower: dict[str, str] = {}
    for key in gym.registry:
        by_lower.setdefault(key.lower(), key)
    found = difflib.get_close_matches(env_id.lower(), by_lower, n=n)
    return [by_lower[k] for k in found]


def _retired_mujoco(env_id: str) -> str | None:
    """The ``-v5`` id replacing a mujoco-py ``-v2``/``-v3`` id, if any."""
    match = re.fullmatch(r"(.+)-v([23])", env_id)
    if match and is_mujoco(f"{match[1]}-v5"):
        return f"{match[1]}-v5"
    return None


def check_env_id(env_id: str) -> None:
    """Raise :class:`RLTeachError` unless ``env_id`` can be made here."""
    replacement = _retired_mujoco(env_id)
    if replacement is not None:
        raise RLTeachError(
            f"{env_id} needs mujoco-py, the retired MuJoCo bindings, which "
            f"rlteach does not install; use {replacement} (same task, on "
            "the maintained mujoco package)"
        )
    if env_id in gym.registry:
        return
    matches = close_matches(env_id)
    if not matches:
        hint = "see gymnasium.pprint_registry() for the available ids"
    elif len(matches) == 1:
        hint = f"did you mean {matches[0]}?"
    else:
        hint = f"did you mean {matches[0]}? (or {', '.join(matches[1:])})"
    raise RLTeachError(f"unknown environment {env_id!r}; {hint}")


def make_env(
    env_id: str,
    seed: int | None = None,
    render_mode: str | None = None,
    for_eval: bool = False,
    **kwargs: Any,
) -> gym.Env:
    r"""Make any environment the book uses.

    Parameters
    ----------
    env_id : str
        A gymnasium id: Atari (``PongNoFrameskip-v4``, ``ALE/Pong-v5``),
        MuJoCo (``Hopper-v5``) or any other registered env
        (``CartPole-v1``, ``Pendulum-v1``).
    seed : int, optional
        If given, the env is reset with it (``reset(seed=seed)``) and its
        action space seeded, so a run's first episode and its random
        actions are reproducible. Later resets continue the seeded stream
        unless given their own seed.
    render_mode : str, optional
        ``"rgb_array"`` for frames from ``env.render()``.
    for_eval : bool
        Atari only: whole games with unclipped rewards (see
        :func:`~rlteach.envs.atari.make_atari`); other envs are the same
        for training and evaluation.
    **kwargs
        Passed on: to ``make_atari`` (``max_episode_steps`` in agent steps,
        ``repeat_action_probability``, ALE options), to ``make_mujoco``
        (``width``, ``height``, env options) or to ``gymnasium.make``.
        ``max_episode_steps=None`` keeps the env's default.

    Returns
    -------
    gymnasium.Env
        A finite ``Box`` action space is rescaled to [-1, 1]
        (:func:`~rlteach.envs.mujoco.rescale_actions`), for MuJoCo and
        classic control (``Pendulum-v1``) alike.

    Raises
    ------
    RLTeachError
        Unknown id (with close matches), retired MuJoCo ``-v2``/``-v3``
        id, a missing dependency or arguments the env does not accept.
    """
    check_env_id(env_id)
    try:
        if is_atari(env_id):
            return make_atari(
                env_id,
                seed=seed,
                for_eval=for_eval,
                render_mode=render_mode,
                **kwargs,
            )
        if is_mujoco(env_id):
            return make_mujoco(
                env_id, seed=seed, render_mode=render_mode, **kwargs
            )
        if kwargs.get("max_episode_steps", 0) is None:
            kwargs.pop("max_episode_steps")
        env = rescale_actions(
            gym.make(env_id, render_mode=render_mode, **kwargs)
        )
    except gym.error.DependencyNotInstalled as err:
        raise RLTeachError(f"cannot make {env_id}: {err}") from err
    except TypeError as err:
        raise RLTeachError(
            f"cannot make {env_id} with arguments {sorted(kwargs)}: {err}"
        ) from err
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def _env_name(env: gym.Env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else "this environment"


def check_discrete(env: gym.Env, algo: str) -> None:
    """Raise :class:`RLTeachError` unless ``env`` has ``Discrete`` actions.

    Example message: "DQN needs a discrete action space; Pendulum-v1 has
    Box(-1.0, 1.0, (1,), float32). Use sac, ddpg or td3."
    """
    space = env.action_space
    if isinstance(space, Discrete):
        return
    hint = f" Use {CONTINUOUS_ALGOS}." if isinstance(space, Box) else ""
    raise RLTeachError(
        f"{algo.upper()} needs a discrete action space; {_env_name(env)} "
        f"has {space}.{hint}"
    )


def check_box(env: gym.Env, algo: str) -> None:
    """Raise :class:`RLTeachError` unless ``env`` has bounded ``Box`` actions.

    The policies act in [-1, 1] and :func:`make_env` rescales a finite Box
    to that; an unbounded Box cannot be rescaled.
    """
    space = env.action_space
    name = _env_name(env)
    if not isinstance(space, Box):
        hint = f" Use {DISCRETE_ALGOS}." if isinstance(space, Discrete) else ""
        raise RLTeachError(
            f"{algo.upper()} needs a continuous (Box) action space; {name} "
            f"has {space}.{hint}"
        )
    if not space.is_bounded("both"):
        raise RLTeachError(
            f"{algo.upper()} needs a bounded Box action space (its actions "
            f"in [-1, 1] are rescaled to the bounds); {name} has {space} "
            "with infinite bounds. Give the env finite action bounds, e.g. "
            "with gymnasium.wrappers.TransformAction."
        )
