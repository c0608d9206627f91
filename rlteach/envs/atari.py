r"""Atari environments with the seed's preprocessing (its section 2.4).

The seed lists eight wrappers, "mostly borrowed from OpenAI baselines":
EpisodicLife, TimeLimit, NoopReset, MaxAndSkip, FireReset, ProcessFrame84,
FrameStack and ClippedReward. :func:`make_atari` applies all eight. Six come
from gymnasium; two, which gymnasium lacks, are written here:

================  ==============================  ========================
seed's wrapper    here                            train / eval
================  ==============================  ========================
NoopReset(30)     ``AtariPreprocessing`` (gym)    both
MaxAndSkip(4)     ``AtariPreprocessing`` (gym)    both
ProcessFrame84    ``AtariPreprocessing`` (gym)    both
TimeLimit         ``TimeLimit`` (gym)             both
EpisodicLife      :class:`EpisodicLife` (here)    training only
FireReset         :class:`FireReset` (here)       both, games with FIRE
FrameStack(4)     ``FrameStackObservation`` (gym) both
ClippedReward     ``TransformReward`` (gym)       training only
================  ==============================  ========================

The table is in wrapping order, innermost first. The seed's list is a list
of ingredients, not a wrapping order: taken literally (EpisodicLife
innermost), the time limit would count emulator frames and restart at every
lost life, and the no-op starts would be replayed after every lost life.
The order above is the one the baselines code the seed borrowed from
actually applies: no-ops, frame skip and the time limit work on the real
game, the loss-of-life episode boundary is laid on top of that, and FIRE
then action 2 are pressed after every reset, pseudo-resets included
(Breakout needs FIRE to serve a new ball after each lost life). Moving the
grayscale/resize step inside FireReset changes nothing, since FireReset
ignores the pixels.

The two hand-written wrappers follow gymnasium's conventions (they record
their constructor arguments with ``gymnasium.utils.RecordConstructorArgs``),
so ``env.spec`` describes the whole stack and ``env.spec.make()`` rebuilds
it, as vector envs, pickling and ``gymnasium.utils.env_checker.check_env``
need. The time limit is gymnasium's ``TimeLimit`` under the name
:class:`AgentStepLimit`, which only records its place in the spec.

Decisions the seed leaves open:

- **Time limit in agent steps.** ``max_episode_steps`` counts agent steps
  (``env.step`` calls, each 4 emulator frames), like every gymnasium
  ``TimeLimit``. The default 27_000 steps is the usual 108_000 frames, i.e.
  30 minutes of play at 60 Hz (Machado et al. 2018). The count covers the
  whole game, the FIRE and action-2 presses after a reset and the NOOP
  after a lost life included, since TimeLimit sits inside FireReset and
  EpisodicLife; it restarts only at real resets. ALE's own frame cap
  (``max_num_frames_per_episode``, 108_000 in the registry) is turned off
  so that this is the only limit; the no-op starts are not counted.
- **Sticky actions.** The emulator always runs with ``frameskip=1`` (the
  ``-v5`` ids default to 4, which would skip twice). The
  ``repeat_action_probability`` is the id's registered one unless given:
  0 for ``*NoFrameskip-v4`` (the deterministic DQN/Rainbow protocol the
  seed used), 0.25 for ``ALE/*-v5`` (Machado et al.'s protocol, which
  makes memorised action sequences fail). Sticky actions apply per
  emulator frame, inside the 4-frame skip, as in ALE itself.
- **Full games in evaluation.** ``for_eval=True`` drops EpisodicLife and
  reward clipping: episodes are whole games scored in game points, still
  capped by the time limit and started with random no-ops.

Rendering: with ``render_mode="rgb_array"``, ``env.render()`` passes
through every wrapper and returns the emulator's original 210x160x3 RGB
frame. Every env also reports ``info["episode"]`` (gymnasium's
``RecordEpisodeStatistics``, placed inside EpisodicLife) at the end of each
real game: ``"r"`` the unclipped game score, ``"l"`` its agent steps.
"""

from __future__ import annotations

from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import (
    AtariPreprocessing,
    FrameStackObservation,
    RecordEpisodeStatistics,
    TimeLimit,
    TransformReward,
)

from rlteach.errors import RLTeachError, require

gym.register_envs(ale_py)

ALE_ENTRY_POINT = "ale_py.env:AtariEnv"
NOOP_MAX = 30
FRAME_SKIP = 4
SCREEN_SIZE = 84
FRAME_STACK = 4
MAX_EPISODE_STEPS = 27_000
"""Agent steps per episode: 108_000 emulator frames at 4 frames a step."""


def is_ale_id(env_id: str) -> bool:
    """True if ``env_id`` is a registered ALE (Atari) environment."""
    spec = gym.registry.get(env_id)
    return spec is not None and spec.entry_point == ALE_ENTRY_POINT


def has_fire_action(env: gym.Env) -> bool:
    """True if the game's action 1 is FIRE (those get :class:`FireReset`)."""
    meanings = env.unwrapped.get_action_meanings()
    return len(meanings) > 1 and meanings[1] == "FIRE"


def clip_reward(reward: float) -> float:
    r"""The seed's reward clipping: :math:`\operatorname{sgn}(r)` in
    {-1, 0, +1} (Mnih et al. 2015)."""
    return float(np.sign(reward))


class EpisodicLife(gym.Wrapper, gym.utils.RecordConstructorArgs):
    r"""End the learning episode at every lost life; reset only at game over.

    ``step`` returns ``terminated=True`` when the number of lives drops (and
    lives remain), so value targets stop bootstrapping there: losing a life
    is "death" for the learner, which speeds up learning (Mnih et al. 2015).
    A life lost on the very step where the time limit truncates the game
    returns ``terminated=True`` and ``truncated=True`` (as the baselines
    wrapper does): the life was lost, whatever else happened.

    The ``reset`` that follows a lost life does not restart the game: it
    takes one NOOP step and the game goes on with one life less. Every
    other ``reset`` (after game over, after a time-limit truncation, or
    one called mid-episode) really resets the emulator. Every step's info
    carries ``info["game_over"]``, true only when the game itself ended
    (not when the time limit cut it: ``truncated`` says that).

    Written here because gymnasium has no equivalent:
    ``AtariPreprocessing(terminal_on_life_loss=True)`` ends the episode on a
    lost life but its ``reset`` always restarts the game, so the agent would
    only ever play first lives and never see a game's later states.

    A ``seed`` passed to a pseudo-reset is ignored (the running game cannot
    be reseeded): seeds take effect at real resets only. Games without
    lives (Pong, Boxing) are unaffected.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.lives = 0
        self.life_lost = False
        self.real_done = True

    def _ale_lives(self) -> int:
        return int(self.env.unwrapped.ale.lives())

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = self._ale_lives()
        # lives > 0: some games reach 0 lives a few frames before game
        # over; the real termination is reported by the game itself.
        self.life_lost = 0 < lives < self.lives and not terminated
        self.lives = lives
        self.real_done = bool(terminated or truncated)
        info["game_over"] = bool(terminated)
        return obs, reward, terminated or self.life_lost, truncated, info

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[Any, dict]:
        if self.life_lost and not self.real_done:
            # A no-op moves past the frame where the life was lost.
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(seed=seed, options=options)
        else:
            obs, info = self.env.reset(seed=seed, options=options)
        self.lives = self._ale_lives()
        self.life_lost = False
        self.real_done = False
        return obs, info


class AgentStepLimit(TimeLimit):
    r"""gymnasium's ``TimeLimit``, remembered in ``env.spec`` where it sits.

    The limit is gymnasium's own wrapper; only its record in ``env.spec``
    changes. ``TimeLimit`` writes itself into ``spec.max_episode_steps``,
    and ``spec.make()`` would then apply it directly on the emulator,
    inside the frame skip, where it would count emulator frames. Recorded
    as an ordinary wrapper instead, it is rebuilt at its own place, above
    the frame skip, counting agent steps.
    """

    @property
    def spec(self):
        return gym.Wrapper.spec.fget(self)


class FireReset(gym.Wrapper, gym.utils.RecordConstructorArgs):
    r"""Press FIRE, then action 2, after every reset, for games that wait.

    Breakout, for instance, serves no ball until FIRE is pressed; an agent
    that has not yet learned to press it would see nothing happen. This is
    the baselines ``FireResetEnv`` that the seed's list names: FIRE
    (action 1), then action 2 (RIGHT in Breakout and Pong, UP in Boxing),
    each step restarting the game should it end. Both steps count towards
    the time limit and their rewards are dropped (0 in practice). Written
    here because gymnasium has no such wrapper. Used only for games whose
    action 1 is FIRE (:func:`has_fire_action`), which have at least three
    actions.
    """

    def __init__(self, env: gym.Env) -> None:
        meanings = env.unwrapped.get_action_meanings()
        require(
            has_fire_action(env) and len(meanings) >= 3,
            f"FireReset needs a game whose action 1 is FIRE (and that has "
            f"an action 2); this one has {meanings}",
        )
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        for action in (1, 2):
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset(options=options)
        return obs, info


def make_atari(
    env_id: str,
    seed: int | None = None,
    for_eval: bool = False,
    max_episode_steps: int | None = MAX_EPISODE_STEPS,
    render_mode: str | None = None,
    repeat_action_probability: float | None = None,
    **ale_kwargs: Any,
) -> gym.Env:
    r"""An Atari env with the seed's eight wrappers (see the module doc).

    Parameters
    ----------
    env_id : str
        Any ALE id: ``PongNoFrameskip-v4``, ``BoxingNoFrameskip-v4``,
        ``ALE/Pong-v5``, ... The emulator always runs at ``frameskip=1``.
    seed : int, optional
        Seeds the first reset (emulator, no-op count, sticky actions) and
        the action space.
    for_eval : bool
        Whole games with unclipped rewards (no EpisodicLife, no clipping).
    max_episode_steps : int, optional
        Time limit in agent steps; ``None`` means the default 27_000
        (= 108_000 emulator frames, 30 minutes of play).
    render_mode : {"rgb_array", "human"}, optional
        Passed to the emulator; ``env.render()`` gives its RGB frame.
    repeat_action_probability : float, optional
        Sticky-action probability; ``None`` keeps the id's (0 for
        ``*NoFrameskip-v4``, 0.25 for ``ALE/*-v5``).
    **ale_kwargs
        More ``ale_py.AtariEnv`` options (``mode``, ``difficulty``,
        ``full_action_space``, ...).

    Returns
    -------
    gymnasium.Env
        Observations uint8 [4, 84, 84] (the last four grayscale frames,
        oldest first), ``Discrete`` actions.
    """
    if not is_ale_id(env_id):
        raise RLTeachError(
            f"{env_id!r} is not an Atari (ALE) environment id; use e.g. "
            "PongNoFrameskip-v4 or ALE/Pong-v5"
        )
    spec = gym.registry[env_id]
    obs_type = ale_kwargs.get("obs_type", spec.kwargs.get("obs_type", "rgb"))
    if obs_type != "rgb":
        raise RLTeachError(
            f"make_atari needs pixel observations, got obs_type={obs_type!r}"
            f" for {env_id}; use the id's rgb version"
        )
    if max_episode_steps is None:
        max_episode_steps = MAX_EPISODE_STEPS
    require(
        max_episode_steps > 0,
        f"max_episode_steps must be > 0, got {max_episode_steps}",
    )
    if repeat_action_probability is not None:
        require(
            0.0 <= repeat_action_probability <= 1.0,
            f"repeat_action_probability must be in [0, 1], got "
            f"{repeat_action_probability}",
        )
        ale_kwargs["repeat_action_probability"] = repeat_action_probability
    ale_kwargs.setdefault("max_num_frames_per_episode", None)
    ale_kwargs["frameskip"] = 1
    env = gym.make(env_id, render_mode=render_mode, **ale_kwargs)
    try:
        env = AtariPreprocessing(
            env,
            noop_max=NOOP_MAX,
            frame_skip=FRAME_SKIP,
            screen_size=SCREEN_SIZE,
            terminal_on_life_loss=False,
            grayscale_obs=True,
            scale_obs=False,
        )
    except gym.error.DependencyNotInstalled as err:
        raise RLTeachError(
            "Atari preprocessing needs OpenCV: pip install "
            "opencv-python-headless"
        ) from err
    env = AgentStepLimit(env, max_episode_steps=max_episode_steps)
    env = RecordEpisodeStatistics(env)
    if not for_eval:
        env = EpisodicLife(env)
    if has_fire_action(env):
        env = FireReset(env)
    env = FrameStackObservation(env, FRAME_STACK)
    if not for_eval:
        env = TransformReward(env, clip_reward)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env
