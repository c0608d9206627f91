"""Benchmark 4: Atari replay memory, rlteach against Stable-Baselines3.

rlteach's :class:`~rlteach.replay.frames.FrameReplay` stores one 84x84
frame per transition and rebuilds the stacks at sample time. This
benchmark allocates one of a million transitions (about 7 GB), fills it
with a stream of stacked frames through ``add``, and reads the process's
resident memory before, after filling and after freeing it. SB3's
``ReplayBuffer`` stores whole stacks; its bytes per transition come from
the sizes of its arrays (built at a small capacity and scaled: a million
would need 56 GB without ``optimize_memory_usage`` and 28 GB with it).
Target: <= 7.2 KB per transition, so that the seed's 3M-transition Boxing
buffer fits a 24 GB machine.

Usage: ``python -m benchmarks.bench_replay [--quick]``
"""

from __future__ import annotations

import gc
import time

import numpy as np

from benchmarks import common
from benchmarks.cli import standalone

NAME = "replay"
TARGET_BYTES = 7200
SIZES = {"tiny": 2_000, "quick": 100_000, "full": 1_000_000}
FRAME, STACK, EPISODE = (84, 84), 4, 1000


def fill(buffer, steps: int, seed: int = 0) -> float:
    """Add ``steps`` transitions of frame stacks; seconds per add."""
    rng = np.random.default_rng(seed)
    pool = rng.integers(0, 256, size=(64, *FRAME), dtype=np.uint8)
    stack = np.repeat(pool[:1], STACK, axis=0)
    t = time.perf_counter()
    for i in range(steps):
        new = pool[(i * 7 + 1) % len(pool)]
        nxt = np.concatenate([stack[1:], new[None]])
        end = (i + 1) % EPISODE == 0
        buffer.add(stack, i % 6, 0.0, nxt, end, False)
        stack = np.repeat(new[None], STACK, axis=0) if end else nxt
    return (time.perf_counter() - t) / steps


def sb3_bytes_per_transition(optimize: bool) -> dict[str, float]:
    """SB3 ReplayBuffer array bytes per stored transition, Pong spaces."""
    from gymnasium import spaces

    from benchmarks.loops import require_sb3

    require_sb3()
    from stable_baselines3.common.buffers import ReplayBuffer

    obs_space = spaces.Box(0, 255, (STACK, *FRAME), np.uint8)
    size = 1000
    buf = ReplayBuffer(
        size,
        obs_space,
        spaces.Discrete(6),
        device="cpu",
        optimize_memory_usage=optimize,
        handle_timeout_termination=not optimize,
    )
    arrays = [
        v for v in vars(buf).values() if isinstance(v, np.ndarray) and v.size
    ]
    total = sum(a.nbytes for a in arrays)
    return {"bytes_per_transition": total / size, "arrays": len(arrays)}


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    from rlteach.replay.frames import FrameReplay
    from rlteach.replay.sum_tree import SumTree

    capacity = SIZES[size]
    load0, t0 = common.load_average(), time.perf_counter()
    gc.collect()
    rss0 = common.rss_bytes()
    buf = FrameReplay(capacity, frame_shape=FRAME, stack=STACK)
    rss_alloc = common.rss_bytes()
    add_s = fill(buf, capacity)
    rss_full = common.rss_bytes()
    nbytes = buf.nbytes
    assert len(buf) > 0.99 * capacity
    del buf
    gc.collect()
    rss_freed = common.rss_bytes()

    per_slot = nbytes / capacity
    resident = (rss_full - rss0) / capacity
    sb3 = {opt: sb3_bytes_per_transition(opt) for opt in (False, True)}
    rows = [
        {
            "case": "rlteach FrameReplay (one frame per transition)",
            "bytes_per_transition": per_slot,
            "resident_bytes_per_transition": resident,
            "gb_at_1m": per_slot * 1e6 / 1e9,
            "resident_gb_filled": (rss_full - rss0) / 1e9,
            "gb_at_3m": per_slot * 3e6 / 1e9,
            "measured": "allocated, filled, RSS",
        }
    ]
    for opt, label in (
        (False, "SB3 ReplayBuffer"),
        (True, "SB3 ReplayBuffer, optimize_memory_usage"),
    ):
        b = sb3[opt]["bytes_per_transition"]
        rows.append(
            {
                "case": label,
                "bytes_per_transition": b,
                "resident_bytes_per_transition": None,
                "gb_at_1m": b * 1e6 / 1e9,
                "resident_gb_filled": None,
                "gb_at_3m": b * 3e6 / 1e9,
                "measured": "array nbytes, scaled",
            }
        )
    for r in rows:
        r["x_rlteach"] = r["bytes_per_transition"] / per_slot
    common.print_table(
        f"Atari replay memory (84x84 frames, stacks of 4; rlteach filled "
        f"at {capacity:,} transitions)",
        [
            "case",
            "bytes/transition",
            "resident bytes/tr.",
            "GB at 1M",
            "GB at 3M",
            "x rlteach",
        ],
        [
            [
                r["case"],
                r["bytes_per_transition"],
                r["resident_bytes_per_transition"],
                r["gb_at_1m"],
                r["gb_at_3m"],
                r["x_rlteach"],
            ]
            for r in rows
        ],
    )
    leaves = 1 << int(np.ceil(np.log2(3_000_000)))
    tree_gb = SumTree(2).nbytes / 4 * leaves / 1e9  # 2 trees, 2L float64
    boxing_gb = per_slot * 3e6 / 1e9 + tree_gb
    machine_gb = common.memory_total_gb()
    print(
        f"seed's Boxing buffer (3M) with prioritized replay: "
        f"{boxing_gb:.1f} GB; this machine has {machine_gb} GB. "
        f"RSS before {rss0 / 1e9:.2f} GB, allocated {rss_alloc / 1e9:.2f}, "
        f"filled {rss_full / 1e9:.2f}, freed {rss_freed / 1e9:.2f}; "
        f"{1e6 * add_s:.1f} us per add"
    )
    return common.result(
        NAME,
        settings={"capacity": capacity, "size": size, "frame": FRAME},
        rows=rows,
        targets={
            "frame_replay_bytes_per_transition": {
                "target": f"<= {TARGET_BYTES} bytes",
                "measured": per_slot,
                "met": per_slot <= TARGET_BYTES,
            },
            "boxing_3m_fits_machine": {
                "target": "3M transitions + PER trees < machine memory",
                "measured": boxing_gb,
                "met": machine_gb is not None and boxing_gb < machine_gb,
            },
        },
        load_before=load0,
        seconds=time.perf_counter() - t0,
    ) | {
        "rss_gb": {
            "before": rss0 / 1e9,
            "allocated": rss_alloc / 1e9,
            "filled": rss_full / 1e9,
            "freed": rss_freed / 1e9,
        },
        "add_us": 1e6 * add_s,
        "boxing_3m_with_per_gb": boxing_gb,
    }


if __name__ == "__main__":
    standalone(run)
