r"""Watch an agent play: headless rollouts, frames, mp4 videos.

:func:`rollout` plays a policy (a trained agent, a run folder or checkpoint,
``"random"``, or any function from observation to action) in an
environment and returns a :class:`Rollout`: the video frames and what
happened at every step (reward, action, and the agent's Q values or
temperature :math:`\alpha` where it has them). :func:`write_video` writes
the frames as an mp4, :func:`show` plays them in a notebook, and
:func:`main` is ``rlteach render``.

What a frame shows depends on the environment:

- Atari: the full-colour game screen (210 x 160). With
  ``side_by_side=True`` the four 84 x 84 greyscale frames the agent sees
  are tiled 2 x 2 and shown to the right of it, scaled to the screen's
  height, so one can compare what the agent sees with what a person sees.
- MuJoCo: an offscreen ``mujoco.Renderer`` of ``width`` x ``height``
  pixels with a tracking camera that follows the torso; shadows,
  reflections and multisample antialiasing are off (together they cost
  about 10x the frame rate on a CPU rasteriser).
- Anything else: the environment's ``rgb_array`` image. CartPole's and
  Pendulum's need pygame (``gymnasium[classic-control]``); without it the
  same pictures are drawn with numpy (:func:`draw_cartpole`,
  :func:`draw_pendulum`).

gymnasium's own ``MujocoRenderer`` is not used for MuJoCo: it fixes the
size when the environment is made, forces a free (not tracking) camera
when no camera is named, and keeps its scene inside a private viewer, so
shadows and reflections cannot be switched off through its API. A
``mujoco.Renderer`` on ``env.unwrapped.model`` / ``.data`` does all three.

Frame ``t`` shows the state in which action ``t`` was chosen; ``reward[t]``
is the reward that action received. The last state of an episode is not
shown, so an episode of ``n`` steps gives ``n`` frames.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import rlteach  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from rlteach.errors import RLTeachError, require
from rlteach.headless import ensure_gl, find_ffmpeg

__all__ = ["Rollout", "rollout", "write_video", "show", "main"]

# Atari consoles draw 60 frames per second; the agent acts every 4th.
_ATARI_HZ = 60.0
_MUJOCO_SIZE = 480
_X264_FAST = ["-preset", "veryfast"]


@dataclass
class Rollout:
    r"""Frames and per-step data of one or more episodes.

    Attributes
    ----------
    frames : np.ndarray
        uint8 ``[T, H, W, 3]``; frame ``t`` is the state action ``t`` saw.
    reward : np.ndarray
        float64 ``[T]``, the environment's (unclipped) reward.
    action : np.ndarray
        ``[T]`` (discrete) or ``[T, D]`` (continuous).
    episode : np.ndarray
        int64 ``[T]``, which episode (0, 1, ...) step ``t`` belongs to.
    q_values : np.ndarray or None
        float ``[T, A]`` when the agent exposes ``q_values(obs)``.
    alpha : np.ndarray or None
        float ``[T]`` when the agent has a temperature ``alpha`` (SAC).
    env_id : str
    fps : float
        Real-time frame rate: one frame per agent step.
    """

    frames: np.ndarray
    reward: np.ndarray
    action: np.ndarray
    episode: np.ndarray
    env_id: str
    fps: float
    q_values: np.ndarray | None = None
    alpha: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.reward)

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self) else 0

    @property
    def returns(self) -> np.ndarray:
        """Undiscounted return of each episode, ``[n_episodes]``."""
        return np.bincount(
            self.episode, weights=self.reward, minlength=self.n_episodes
        )

    @property
    def lengths(self) -> np.ndarray:
        """Number of steps of each episode, ``[n_episodes]``."""
        return np.bincount(self.episode, minlength=self.n_episodes)


@dataclass
class _Record:
    """Per-step data collected while frames stream elsewhere."""

    reward: list = field(default_factory=list)
    action: list = field(default_factory=list)
    episode: list = field(default_factory=list)
    q_values: list = field(default_factory=list)
    alpha: list = field(default_factory=list)


# --------------------------------------------------------------------------
# environments


def _env_kind(env_id: str) -> str:
    """``"atari"``, ``"mujoco"`` or ``"pixels"`` (anything else)."""
    from rlteach.envs import is_atari, is_mujoco

    if is_atari(env_id):
        return "atari"
    if is_mujoco(env_id):
        return "mujoco"
    return "pixels"


def _make(env_id: str, seed: int, render_mode: str | None):
    from rlteach.envs import make_env

    return make_env(env_id, seed=seed, render_mode=render_mode, for_eval=True)


def _wrappers(env) -> Iterator[Any]:
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


def _atari_fps(env) -> float:
    skip = 1
    for w in _wrappers(env):
        # MaxAndSkipObservation's _skip, AtariPreprocessing's frame_skip
        skip *= int(vars(w).get("_skip", vars(w).get("frame_skip", 1)))
    frameskip = getattr(env.unwrapped, "_frameskip", 1)
    skip *= frameskip if isinstance(frameskip, int) else 1
    return _ATARI_HZ / skip


def _resize_nearest(image: np.ndarray, height: int, width: int):
    """Nearest-neighbour resize of ``[h, w, ...]`` to ``[height, width]``."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    rows = (np.arange(height) * h) // height
    cols = (np.arange(width) * w) // width
    return image[rows[:, None], cols[None, :]]


def tile_stack(stack: np.ndarray, height: int) -> np.ndarray:
    r"""Tile a ``[4, 84, 84]`` frame stack 2 x 2 as an RGB square image.

    Oldest frame top left, newest bottom right; scaled (nearest neighbour)
    to ``[height, height, 3]`` uint8.
    """
    stack = np.asarray(stack)
    require(
        stack.ndim == 3 and stack.shape[0] == 4,
        f"side_by_side needs 4 stacked frames [4, H, W]; the observation "
        f"has shape {stack.shape}. Use an Atari env made by make_env.",
    )
    top = np.concatenate([stack[0], stack[1]], axis=1)
    bottom = np.concatenate([stack[2], stack[3]], axis=1)
    grid = np.concatenate([top, bottom], axis=0).astype(np.uint8)
    grid = _resize_nearest(grid, height, height)
    mid = height // 2
    grid[mid - 1 : mid + 1, :] = 0  # dark lines between the four frames
    grid[:, mid - 1 : mid + 1] = 0
    grid[:, :2] = 0
    return np.repeat(grid[:, :, None], 3, axis=2)


def _near_segment(image: np.ndarray, start, delta, margin: float):
    """The pixels around a segment, for drawing a rod.

    The segment runs from ``start`` to ``start + delta`` (``(row, col)``).
    Returns the view of ``image`` over its bounding box widened by
    ``margin`` pixels, each pixel's row and column offsets from ``start``,
    and the row and column offsets of each pixel from its nearest point on
    the segment.
    """
    height, width = image.shape[:2]
    (r_a, c_a), (dr, dc) = start, delta
    r_b, c_b = r_a + dr, c_a + dc
    r0 = int(np.clip(np.floor(min(r_a, r_b) - margin), 0, height))
    r1 = int(np.clip(np.ceil(max(r_a, r_b) + margin), 0, height))
    c0 = int(np.clip(np.floor(min(c_a, c_b) - margin), 0, width))
    c1 = int(np.clip(np.ceil(max(c_a, c_b) + margin), 0, width))
    rows = np.arange(r0, r1, dtype=np.float64)[:, None] - r_a
    cols = np.arange(c0, c1, dtype=np.float64)[None, :] - c_a
    t = np.clip((rows * dr + cols * dc) / (dr**2 + dc**2), 0.0, 1.0)
    return image[r0:r1, c0:c1], rows, cols, (rows - t * dr, cols - t * dc)


def draw_cartpole(env) -> np.ndarray:
    r"""Draw CartPole's state as a 400 x 600 RGB image with numpy only.

    The same picture as gymnasium's pygame renderer (track, black cart,
    brown pole, blue axle), for installations without pygame.
    ``env`` is the unwrapped ``CartPoleEnv`` (``state``, ``x_threshold``,
    ``length``).
    """
    height, width = 400, 600
    x, _, theta, _ = np.asarray(env.state, dtype=np.float64)
    scale = width / (2 * env.x_threshold)
    pole_len = scale * 2 * env.length
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    track = height - 100  # rows count down from the top
    img[track, :] = 0
    cart_x = x * scale + width / 2
    top, bottom = track - 25, track + 5
    left = int(np.clip(round(cart_x - 25), 0, width))
    right = int(np.clip(round(cart_x + 25), 0, width))
    img[top:bottom, left:right] = 0
    axle_r, axle_c = track - 17.5, cart_x
    tip_r = axle_r - pole_len * np.cos(theta)
    tip_c = axle_c + pole_len * np.sin(theta)
    box, rows, cols, (er, ec) = _near_segment(
        img, (axle_r, axle_c), (tip_r - axle_r, tip_c - axle_c), 6
    )
    box[er**2 + ec**2 <= 25.0] = (202, 152, 101)  # 5 px from the centre
    box[rows**2 + cols**2 <= 25.0] = (129, 132, 203)
    return img


def draw_pendulum(env, size: int = 500) -> np.ndarray:
    r"""Draw Pendulum's state as a ``size`` x ``size`` RGB image, numpy only.

    gymnasium's picture without pygame: the pivot at the centre, the red
    rod at angle :math:`\theta` (0 is upright, as in the env), and a blue
    bar at the bottom for the last torque applied (gymnasium draws an
    arrow), right for positive, its length the torque over ``max_torque``.
    ``env`` is the unwrapped ``PendulumEnv`` (``state``, ``last_u``,
    ``max_torque``).
    """
    theta = float(np.asarray(env.state, dtype=np.float64)[0])
    image = np.full((size, size, 3), 255, np.uint8)
    centre, length = size / 2, 0.38 * size
    rod = (-length * np.cos(theta), length * np.sin(theta))
    width = 0.04 * size
    box, rows, cols, (er, ec) = _near_segment(
        image, (centre, centre), rod, int(np.ceil(width)) + 1
    )
    box[np.hypot(er, ec) < width] = (204, 77, 77)
    box[np.hypot(rows, cols) < 0.025 * size] = (40, 40, 40)
    if env.last_u is not None:
        bar = float(env.last_u) / float(env.max_torque) * 0.4 * size
        lo, hi = sorted((int(centre), int(round(centre + bar))))
        image[int(0.92 * size) : int(0.95 * size), lo : hi + 1] = (
            60,
            110,
            200,
        )
    return image


# numpy drawings for the classic-control envs whose renderer needs pygame,
# recognised by an attribute of the unwrapped env
_DRAWINGS = (("x_threshold", draw_cartpole), ("max_torque", draw_pendulum))


class _MujocoCamera:
    """Offscreen renderer with a camera tracking the torso.

    ``fast`` turns off shadows, reflections and multisample antialiasing:
    on a software rasteriser (Mesa llvmpipe) each costs a factor of 2-4 in
    frames per second (``benchmarks/bench_render.py``).
    """

    def __init__(self, env, width: int, height: int, fast: bool = True):
        import mujoco

        u = env.unwrapped
        self.model, self.data = u.model, u.data
        vis = self.model.vis.global_
        vis.offwidth = max(int(vis.offwidth), width)
        vis.offheight = max(int(vis.offheight), height)
        if fast:  # read when the GL context is made, so set it first
            self.model.vis.quality.offsamples = 0
        self.renderer = mujoco.Renderer(self.model, height, width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(not fast)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(not fast)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        torso = mujoco.mj_name2id(
            self.model, mujoco.mjtObj.mjOBJ_BODY, "torso"
        )
        self.camera.trackbodyid = torso if torso >= 0 else 1
        cfg = getattr(
            getattr(u, "mujoco_renderer", None), "default_cam_config", None
        )
        cfg = cfg or {}
        self.camera.distance = float(
            cfg.get("distance", 0.5 * self.model.stat.extent)
        )
        self.camera.elevation = float(cfg.get("elevation", -20.0))
        self.camera.azimuth = float(cfg.get("azimuth", 90.0))

    def __call__(self) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


# --------------------------------------------------------------------------
# policies


def _resolve_policy(policy, env_id: str | None):
    """Return ``(agent_or_None, act_fn_or_None, env_id)``."""
    if isinstance(policy, str) and policy == "random":
        require(
            env_id is not None,
            "policy='random' needs an environment: pass env_id "
            "(CLI: --env ID).",
        )
        return None, None, env_id
    if isinstance(policy, (str, os.PathLike)):
        path = Path(policy)
        require(
            path.exists(),
            f"run folder or checkpoint {str(path)!r} does not exist; pass "
            "a run folder, a .pt checkpoint, or 'random' with an env id.",
        )
        try:
            from rlteach.agents import load_agent
        except ImportError as err:
            raise RLTeachError(
                "loading a run needs rlteach.agents.load_agent, which this "
                "installation lacks."
            ) from err
        policy = load_agent(path)
    if hasattr(policy, "act"):
        agent = policy
        trained_on = getattr(getattr(agent, "cfg", None), "env_id", None)
        require(
            env_id is None or trained_on is None or env_id == trained_on,
            f"the agent was trained on {trained_on}, not {env_id}: drop "
            "--env to render it on its own env.",
        )
        if env_id is None:
            env_id = trained_on
        require(
            env_id is not None,
            "the agent's config has no env_id; pass env_id.",
        )
        return agent, None, env_id
    if callable(policy):
        require(
            env_id is not None,
            "a policy function needs an environment: pass env_id.",
        )
        return None, policy, env_id
    raise RLTeachError(
        f"policy must be an agent, a run folder or checkpoint path, "
        f"'random', or a function obs -> action; got "
        f"{type(policy).__name__}."
    )


# --------------------------------------------------------------------------
# the rollout loop


def _takes_obs_only(fn) -> bool:
    """Whether ``fn`` can be called as ``fn(obs)``: DQN's ``q_values(obs)``
    can, DDPG's ``q_values(obs, action)`` (a critic) cannot."""
    if not callable(fn):
        return False
    try:
        inspect.signature(fn).bind(None)
    except (TypeError, ValueError):
        return False
    return True


class _Player:
    """Environment, renderer and policy of one rollout; yields frames."""

    def __init__(
        self,
        policy,
        env_id: str | None,
        seed: int,
        width: int | None,
        height: int | None,
        side_by_side: bool,
    ):
        agent, act_fn, env_id = _resolve_policy(policy, env_id)
        for name, value in (("width", width), ("height", height)):
            require(
                value is None or (isinstance(value, int) and value > 0),
                f"{name} must be a positive number of pixels; got {value!r}.",
            )
        self.agent, self.act_fn, self.env_id = agent, act_fn, env_id
        self.seed = seed
        self.kind = _env_kind(env_id)
        require(
            not side_by_side or self.kind == "atari",
            f"side_by_side shows the Atari frame stack; {env_id} is not an "
            "Atari env.",
        )
        self.side_by_side = side_by_side
        self.width, self.height = width, height
        self.camera = None
        self._draw = None
        if self.kind == "mujoco":
            ensure_gl()
            self.env = _make(env_id, seed, None)
            self.camera = _MujocoCamera(
                self.env, width or _MUJOCO_SIZE, height or _MUJOCO_SIZE
            )
            self.fps = 1.0 / float(self.env.unwrapped.dt)
        else:
            self.env = _make(env_id, seed, "rgb_array")
            if self.kind == "atari":
                self.fps = _atari_fps(self.env)
            else:
                self.fps = float(self.env.metadata.get("render_fps") or 30)
        self.env.action_space.seed(seed)
        self.has_q = _takes_obs_only(getattr(agent, "q_values", None))
        self.has_alpha = agent is not None and hasattr(agent, "alpha")

    def _render_pixels(self) -> np.ndarray:
        if self._draw is not None:
            return self._draw(self.env.unwrapped)
        from gymnasium.error import DependencyNotInstalled

        try:
            return np.asarray(self.env.render())
        except DependencyNotInstalled as err:
            unwrapped = self.env.unwrapped
            drawings = [d for a, d in _DRAWINGS if hasattr(unwrapped, a)]
            if not drawings:
                raise RLTeachError(
                    f"rendering {self.env_id} needs pygame: pip install "
                    '"gymnasium[classic-control]==1.4.0".'
                ) from err
            self._draw = drawings[0]
            return self._draw(unwrapped)

    def frame(self, obs) -> np.ndarray:
        if self.camera is not None:
            return self.camera()
        image = self._render_pixels()
        require(
            image.ndim == 3 and image.shape[2] == 3,
            f"{self.env_id} did not render an RGB image (got shape "
            f"{image.shape}); make it with render_mode='rgb_array'.",
        )
        if self.width is not None or self.height is not None:
            image = _resize_nearest(
                image,
                self.height or image.shape[0],
                self.width or image.shape[1],
            )
        if self.side_by_side:
            stack = tile_stack(obs, image.shape[0])
            image = np.concatenate([image, stack], axis=1)
        return np.ascontiguousarray(image, dtype=np.uint8)

    def act(self, obs):
        if self.agent is not None:
            return self.agent.act(obs, explore=False)
        if self.act_fn is not None:
            return self.act_fn(obs)
        return self.env.action_space.sample()

    def play(
        self,
        episodes: int,
        max_steps: int | None,
        record: _Record,
        bar=None,
    ) -> Iterator[np.ndarray]:
        """Yield frames; append the per-step data to ``record``."""
        for ep in range(episodes):
            obs, _ = self.env.reset(seed=self.seed if ep == 0 else None)
            steps = 0
            while True:
                yield self.frame(obs)
                action = self.act(obs)
                if self.has_q:
                    q = self.agent.q_values(obs)
                    record.q_values.append(np.asarray(q, dtype=np.float64))
                if self.has_alpha:
                    record.alpha.append(float(self.agent.alpha))
                obs, reward, terminated, truncated, _ = self.env.step(action)
                record.reward.append(float(reward))
                record.action.append(np.asarray(action))
                record.episode.append(ep)
                steps += 1
                if bar is not None:
                    bar.update(1)
                if terminated or truncated:
                    break
                if max_steps is not None and steps >= max_steps:
                    break
            if bar is not None:
                bar.set_postfix(
                    episode=ep + 1, ret=f"{_episode_return(record, ep):.1f}"
                )
        if bar is not None:  # episodes may end before their time limit
            bar.total = bar.n
            bar.refresh()

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
        self.env.close()


def _episode_return(record: _Record, ep: int) -> float:
    return float(
        sum(
            r
            for r, e in zip(record.reward, record.episode, strict=True)
            if e == ep
        )
    )


def _check_counts(episodes: int, max_steps: int | None) -> None:
    require(
        isinstance(episodes, int) and episodes >= 1,
        f"episodes must be an integer >= 1; got {episodes!r}.",
    )
    require(
        max_steps is None or (isinstance(max_steps, int) and max_steps >= 1),
        f"max_steps must be None or an integer >= 1; got {max_steps!r}.",
    )


def _bar(player: _Player, episodes: int, max_steps, progress: bool):
    from rlteach.training.progress import progress_bar

    limit = max_steps
    if limit is None and player.env.spec is not None:
        limit = player.env.spec.max_episode_steps
    if limit is None and player.env.has_wrapper_attr("_max_episode_steps"):
        # Atari's limit is a wrapper above the frame skip, not in the spec
        limit = player.env.get_wrapper_attr("_max_episode_steps")
    total = episodes * limit if limit else None
    return progress_bar(
        total=total, desc=f"render {player.env_id}", disable=not progress
    )


def _finish(record: _Record, frames: np.ndarray, player: _Player) -> Rollout:
    return Rollout(
        frames=frames,
        reward=np.asarray(record.reward, dtype=np.float64),
        action=np.stack(record.action) if record.action else np.zeros(0),
        episode=np.asarray(record.episode, dtype=np.int64),
        env_id=player.env_id,
        fps=player.fps,
        q_values=np.stack(record.q_values) if record.q_values else None,
        alpha=np.asarray(record.alpha) if record.alpha else None,
    )


def rollout(
    policy,
    env_id: str | None = None,
    episodes: int = 1,
    seed: int = 0,
    max_steps: int | None = None,
    width: int | None = None,
    height: int | None = None,
    side_by_side: bool = False,
    progress: bool = True,
) -> Rollout:
    r"""Play ``policy`` for some episodes and keep every frame.

    Parameters
    ----------
    policy
        An agent (anything with ``act(obs, explore)``; it acts greedily,
        ``explore=False``), a run folder or checkpoint path (loaded with
        ``rlteach.agents.load_agent``), ``"random"`` (uniform actions from
        the action space, seeded by ``seed``), or a function obs -> action.
    env_id : str, optional
        The environment; defaults to the agent's ``cfg.env_id``. Required
        for ``"random"`` and for functions. Made with
        ``rlteach.envs.make_env(..., for_eval=True)``: unclipped rewards,
        full episodes.
    episodes : int
        Episodes to play; the first reset uses ``seed``.
    seed : int
        Seed of the first reset and of the action space.
    max_steps : int, optional
        Cut each episode after this many steps.
    width, height : int, optional
        Frame size. MuJoCo renders at this size (480 x 480 when not given).
        Other environments give their own image (Atari 210 x 160, CartPole
        400 x 600, Pendulum 500 x 500), resized nearest-neighbour when a
        size is given.
    side_by_side : bool
        Atari only: show the agent's 4 x 84 x 84 stack to the right.
    progress : bool
        Show a tqdm progress bar (``RLTEACH_QUIET=1`` hides it too).

    Returns
    -------
    Rollout
        ``frames`` uint8 ``[T, H, W, 3]`` and per-step data.

    Notes
    -----
    Frames take ``T * H * W * 3`` bytes: a 1,000-step 480 x 480 rollout is
    0.7 GB. To write a long video without keeping it, use
    ``rlteach render`` (it streams frames to ffmpeg).
    """
    _check_counts(episodes, max_steps)
    player = _Player(policy, env_id, seed, width, height, side_by_side)
    record = _Record()
    try:
        with _bar(player, episodes, max_steps, progress) as bar:
            frames = list(player.play(episodes, max_steps, record, bar))
    finally:
        player.close()
    return _finish(record, np.stack(frames), player)


# --------------------------------------------------------------------------
# videos


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad odd sizes by one edge pixel: h264 in yuv420p needs even sizes."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def _as_frames(frames) -> tuple[Iterator[np.ndarray], float | None]:
    if isinstance(frames, Rollout):
        return iter(frames.frames), frames.fps
    if isinstance(frames, np.ndarray):
        require(
            frames.ndim == 4 and frames.shape[-1] == 3,
            f"frames must be uint8 [T, H, W, 3]; got shape {frames.shape}.",
        )
        return iter(frames), None
    return iter(frames), None


VIDEO_SUFFIXES = (".mp4", ".gif", ".webm", ".mkv", ".mov", ".avi")


def _umask() -> int:
    from rlteach.training.run import current_umask

    return current_umask()


def check_video_path(path: str | os.PathLike) -> None:
    """Refuse an output path whose extension is not a video container."""
    suffix = Path(path).suffix.lower()
    require(
        suffix != "",
        f"video path {str(path)!r} has no extension; use e.g. video.mp4.",
    )
    require(
        suffix in VIDEO_SUFFIXES,
        f"--out {str(path)!r} is not a video file name; end it in one of "
        f"{', '.join(VIDEO_SUFFIXES)} (e.g. video.mp4).",
    )


def write_video(
    frames: np.ndarray | Rollout | Iterable[np.ndarray],
    path: str | os.PathLike,
    fps: float | None = None,
) -> Path:
    r"""Write frames to a video file (mp4/h264; ``.gif`` also works).

    The video is written to a temporary file beside ``path`` and renamed
    into place, so a failure never leaves a half-written video.

    Parameters
    ----------
    frames
        uint8 ``[T, H, W, 3]``, a :class:`Rollout`, or an iterable of
        ``[H, W, 3]`` frames (streamed to ffmpeg, never all in memory).
    path
        Output file; its suffix picks the container (``.mp4``, ``.gif``,
        ``.webm``, ...).
    fps : float, optional
        Frames per second; defaults to the rollout's real-time rate.
        Required for arrays and iterables.

    Returns
    -------
    pathlib.Path
        ``path``. Frames of odd width or height are padded by one pixel.
    """
    import mediapy

    path = Path(path)
    it, default_fps = _as_frames(frames)
    fps = default_fps if fps is None else fps
    require(
        fps is not None and float(fps) > 0,
        f"fps must be a positive number of frames per second; got {fps!r}.",
    )
    check_video_path(path)
    find_ffmpeg()
    first = next(it, None)
    require(first is not None, "no frames to write: the rollout is empty.")
    first = _even(np.asarray(first))
    require(
        first.ndim == 3 and first.shape[2] == 3,
        f"frames must be [H, W, 3] RGB; got a frame of shape {first.shape}.",
    )
    codec = "gif" if path.suffix.lower() == ".gif" else "h264"
    options = {}
    if codec == "h264":
        # x264's "veryfast" preset encodes ~3x faster than its default for
        # ~15% more bytes; qp as mediapy picks it by frame size.
        small = first.shape[0] * first.shape[1] <= 640 * 480
        options = dict(qp=20 if small else 28, ffmpeg_args=_X264_FAST)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix
    )
    os.close(fd)
    try:
        with mediapy.VideoWriter(
            tmp, shape=first.shape[:2], fps=float(fps), codec=codec, **options
        ) as writer:
            writer.add_image(first)
            for frame in it:
                writer.add_image(_even(np.asarray(frame)))
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def show(rollout: Rollout | np.ndarray, fps: float | None = None, **kw):
    r"""Play a rollout inline in a notebook (``mediapy.show_video``).

    Extra keyword arguments (``height``, ``title``, ``loop``, ...) go to
    ``mediapy.show_video``.
    """
    import mediapy

    if isinstance(rollout, Rollout):
        frames, fps = rollout.frames, rollout.fps if fps is None else fps
    else:
        frames = np.asarray(rollout)
    require(fps is not None, "fps is required when showing a frame array.")
    find_ffmpeg()
    return mediapy.show_video(frames, fps=fps, **kw)


# --------------------------------------------------------------------------
# command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rlteach render",
        description="Roll out an agent headless and write a video.",
    )
    p.add_argument(
        "run",
        metavar="RUN_OR_CHECKPOINT",
        help="a run folder, a .pt checkpoint, or 'random' (with --env)",
    )
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--out", default="video.mp4", help="output video file")
    p.add_argument("--env", default=None, help="env id (default: the run's)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument(
        "--fps", type=float, default=None, help="default: real time"
    )
    p.add_argument(
        "--side-by-side",
        action="store_true",
        help="Atari: show the agent's 84x84 frame stack beside the game",
    )
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    r"""``rlteach render RUN_OR_CHECKPOINT --episodes 1 --out video.mp4``.

    Frames stream to ffmpeg as they are rendered, so long videos need no
    memory. Raises :class:`RLTeachError` on user errors (the top-level
    CLI prints it and exits with status 2).
    """
    args = _parser().parse_args(argv)
    _check_counts(args.episodes, args.max_steps)
    require(
        args.fps is None or (math.isfinite(args.fps) and args.fps > 0),
        f"--fps must be a positive number of frames per second, got "
        f"{args.fps}.",
    )
    require(
        0 <= args.seed < 2**31,
        f"--seed must be in [0, 2**31), got {args.seed}",
    )
    check_video_path(args.out)
    find_ffmpeg()
    player = _Player(
        args.run,
        args.env,
        args.seed,
        args.width,
        args.height,
        args.side_by_side,
    )
    record = _Record()
    try:
        with _bar(player, args.episodes, args.max_steps, not args.quiet) as b:
            frames = player.play(args.episodes, args.max_steps, record, b)
            out = write_video(frames, args.out, args.fps or player.fps)
    finally:
        player.close()
    returns = [_episode_return(record, ep) for ep in range(args.episodes)]
    print(
        f"wrote {out}: {len(record.reward)} frames, {args.episodes} "
        f"episode(s) of {player.env_id}, returns "
        + ", ".join(f"{r:.1f}" for r in returns)
    )
    return 0


if __name__ == "__main__":
    import sys

    try:
        sys.exit(main())
    except RLTeachError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
