"""Benchmark 1: SAC training speed, rlteach against Stable-Baselines3.

The seed preset (batch 32, two 256x256 critics and a 256x256 policy, one
gradient step per env step, fixed alpha = 0.2) on Hopper-v5, both sides
in this process, alternating run by run, at the same torch thread count.
Reports env steps per second of the training loop after ``learning_starts``
and the ratio rlteach / SB3 (target: >= 5).

Usage: ``python -m benchmarks.bench_sac [--quick] [--repeats N]``
"""

from __future__ import annotations

import time

from benchmarks import common, loops
from benchmarks.cli import standalone

NAME = "sac"
SIZES = {
    "tiny": loops.LoopSize(learning_starts=64, warmup=4, steps=16),
    "quick": loops.LoopSize(learning_starts=500, warmup=50, steps=250),
    "full": loops.LoopSize(learning_starts=1000, warmup=200, steps=1200),
}
REPEATS = {"tiny": 1, "quick": 1, "full": 3}
TARGET = 5.0


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    loop = SIZES[size]
    repeats = repeats or REPEATS[size]
    load0, t0 = common.load_average(), time.perf_counter()
    common.set_threads(threads)
    seeds = iter(range(10**6))

    def case(fn):
        return lambda: fn(loop, next(seeds) % 3, threads)

    samples = common.alternate(
        {
            "rlteach": case(loops.rlteach_sac),
            "sb3": case(loops.sb3_sac),
        },
        rounds=repeats,
        warmup=0,
    )
    rows, ratio = common.speed_rows(
        ("rlteach SAC", samples["rlteach"]), ("SB3 SAC", samples["sb3"])
    )
    common.print_speed_table(
        f"SAC seed preset, {loops.SAC_ENV}: training env steps/s "
        f"(medians of {repeats}; {threads} torch thread(s))",
        rows,
    )
    return common.result(
        NAME,
        settings={
            "env_id": loops.SAC_ENV,
            "preset": "seed",
            "size": size,
            "repeats": repeats,
            "threads": threads,
            "learning_starts": loop.learning_starts,
            "untimed_training_steps": loop.warmup,
            "timed_steps": loop.steps,
        },
        rows=rows,
        targets={
            "sac_vs_sb3": {
                "target": f">= {TARGET}x SB3 steps/s",
                "measured": ratio,
                "met": ratio >= TARGET,
            }
        },
        load_before=load0,
        seconds=time.perf_counter() - t0,
    )


if __name__ == "__main__":
    standalone(run)
