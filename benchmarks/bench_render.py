"""Frames per second of headless MuJoCo rendering (Hopper-v5, 480 x 480).

Measures, in one process on this machine:

- env steps/s of a random rollout without rendering (the baseline),
- render-only frames/s (``mujoco.Renderer`` with the tracking camera),
  with shadows, reflections and 4x MSAA off (what ``rlteach.render``
  uses) and on (MuJoCo's defaults),
- frames/s of ``rlteach.render.rollout`` (stepping + rendering),
- the wall time of a 1,000-frame mp4 written through the streaming path of
  ``rlteach render`` (rendering + h264 encoding).

Prints a table and writes ``results/bench/render.json``. Absolute numbers
depend on the machine (CPU, GL driver: llvmpipe on a CPU-only box); the
ratios against the no-render rollout are what carry over.

Usage: ``python benchmarks/bench_render.py [--frames 300] [--size 480]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import rlteach  # noqa: F401  (MUJOCO_GL before mujoco)
from rlteach import render
from rlteach.envs import make_env
from rlteach.headless import ensure_gl

ENV_ID = "Hopper-v5"


def bench_env_only(n: int, seed: int = 0) -> float:
    """Random rollout without rendering: env steps per second."""
    env = make_env(ENV_ID, seed=seed)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return n / dt


def bench_render_only(n: int, size: int, fast: bool) -> float:
    """Frames per second of update_scene + render while stepping."""
    env = make_env(ENV_ID, seed=0)
    camera = render._MujocoCamera(env, size, size, fast=fast)
    for _ in range(5):  # warm up the context
        camera()
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(env.action_space.sample())
        camera()
    dt = time.perf_counter() - t0
    camera.close()
    env.close()
    return n / dt


def bench_rollout(n: int, size: int) -> tuple[float, int]:
    """rlteach.render.rollout of 10 episodes a call: (frames/s, frames)."""
    frames = 0
    t0 = time.perf_counter()
    seed = 0
    while frames < n:
        ro = render.rollout(
            "random",
            ENV_ID,
            episodes=10,
            seed=seed,
            width=size,
            height=size,
            progress=False,
        )
        frames += len(ro)
        seed += 1
    return frames / (time.perf_counter() - t0), frames


def bench_encode(frames: np.ndarray, n: int) -> float:
    """Frames per second of write_video alone (h264), n frames."""
    reps = -(-n // len(frames))
    clip = np.concatenate([frames] * reps)[:n]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        render.write_video(clip, Path(tmp) / "e.mp4", 125)
        return n / (time.perf_counter() - t0)


def bench_video(n: int, size: int) -> tuple[float, float]:
    """A streamed n-frame mp4: (wall seconds, encoded MB)."""
    t0 = time.perf_counter()
    player = render._Player("random", ENV_ID, 0, size, size, False)
    record = render._Record()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "hopper.mp4"
        frames = itertools.islice(player.play(10**6, None, record), n)
        render.write_video(frames, out, player.fps)
        mb = out.stat().st_size / 1e6
    player.close()
    return time.perf_counter() - t0, mb


def gl_renderer() -> str:
    """The OpenGL renderer string (e.g. llvmpipe), when it can be read."""
    try:
        import mujoco
        from OpenGL import GL

        ctx = mujoco.GLContext(8, 8)
        ctx.make_current()
        name = GL.glGetString(GL.GL_RENDERER).decode()
        ctx.free()
        return name
    except Exception as err:  # informational only
        return f"unknown ({type(err).__name__})"


def bench_setup(size: int) -> float:
    """Seconds of a rollout call's fixed cost (env, GL context, 1 frame)."""
    t0 = time.perf_counter()
    render.rollout(
        "random",
        ENV_ID,
        max_steps=1,
        width=size,
        height=size,
        progress=False,
    )
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--size", type=int, default=480)
    p.add_argument("--video-frames", type=int, default=1000)
    p.add_argument(
        "--repeats", type=int, default=3, help="interleaved; medians"
    )
    p.add_argument("--out", default="results/bench/render.json")
    args = p.parse_args()

    load = os.getloadavg()[0]  # other work on the machine slows all rows
    backend = ensure_gl()
    n, size = args.frames, args.size
    samples: dict[str, list[float]] = {}

    def add(key: str, value: float) -> None:
        samples.setdefault(key, []).append(value)

    # Interleave the measures so that load from other processes on the
    # machine hits them alike; the ratios use the same repeat's baseline.
    for _ in range(args.repeats):
        env_sps = bench_env_only(5 * n)
        add("env", env_sps)
        add("fast", bench_render_only(n, size, fast=True))
        add("slow", bench_render_only(max(n // 10, 10), size, fast=False))
        roll, _ = bench_rollout(n, size)
        add("roll", roll)
        add("ratio", roll / env_sps)
        add("setup", bench_setup(size))
    some = render.rollout(
        "random", ENV_ID, width=size, height=size, progress=False
    )
    encode = bench_encode(some.frames, args.video_frames)
    video_s, video_mb = bench_video(args.video_frames, size)
    med = {k: float(np.median(v)) for k, v in samples.items()}
    env_sps = med["env"]

    rows = [
        ("env steps, no rendering", env_sps),
        ("render only (rlteach: no shadow/refl/MSAA)", med["fast"]),
        ("render only, MuJoCo defaults", med["slow"]),
        ("rollout + render (rlteach.render.rollout)", med["roll"]),
        ("h264 encode only (write_video)", encode),
    ]
    print(
        f"{ENV_ID} at {size}x{size}, MUJOCO_GL={backend}, "
        f"{os.cpu_count()} CPUs, load average {load:.1f} at start; "
        f"medians of {args.repeats}"
    )
    print(f"{'measure':44s} {'per s':>9s} {'vs no-render':>13s}")
    for name, rate in rows:
        print(f"{name:44s} {rate:9.1f} {rate / env_sps:13.4f}")
    print(
        f"fixed cost of one rollout call (env + GL context): "
        f"{med['setup']:.2f} s"
    )
    print(
        f"{args.video_frames}-frame mp4 (render + encode, streamed): "
        f"{video_s:.1f} s, {video_mb:.1f} MB"
    )

    result = {
        "env_id": ENV_ID,
        "size": [size, size],
        "mujoco_gl": backend,
        "gl_renderer": gl_renderer(),
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": load,
        "machine": platform.machine(),
        "python": platform.python_version(),
        "repeats": args.repeats,
        "env_steps_per_s_no_render": env_sps,
        "render_only_fps": med["fast"],
        "render_only_fps_mujoco_defaults": med["slow"],
        "rollout_render_fps": med["roll"],
        "ratio_rollout_render_vs_no_render": med["ratio"],
        "rollout_call_fixed_s": med["setup"],
        "encode_fps": encode,
        "video_frames": args.video_frames,
        "video_wall_s": video_s,
        "video_mb": video_mb,
        "samples": samples,
        "note": "absolute numbers are machine-dependent; see the ratios",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
