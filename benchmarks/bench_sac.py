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
    rows = []
    for name, label in (("rlteach", "rlteach SAC"), ("sb3", "SB3 SAC")):
        s = samples[name]
        rows.append(
            {
                "case": label,
                "steps_per_s": 1.0 / common.median(s, "wall"),
                "ms_per_step": 1e3 * common.median(s, "wall"),
                "cpu_ms_per_step": 1e3 * common.median(s, "cpu"),
                "samples": s,
            }
        )
    ratio = common.paired_ratio(samples["sb3"], samples["rlteach"], "wall")
    ratio_cpu = common.paired_ratio(samples["sb3"], samples["rlteach"], "cpu")
    rows[0]["vs_sb3"] = ratio
    rows[0]["vs_sb3_cpu"] = ratio_cpu
    rows[1]["vs_sb3"] = rows[1]["vs_sb3_cpu"] = 1.0
    common.print_table(
        f"SAC seed preset, {loops.SAC_ENV}: training env steps/s "
        f"(medians of {repeats}; {threads} torch thread(s))",
        ["case", "steps/s", "ms/step", "CPU ms/step", "x SB3", "x SB3 CPU"],
        [
            [
                r["case"],
                r["steps_per_s"],
                r["ms_per_step"],
                r["cpu_ms_per_step"],
                r["vs_sb3"],
                r["vs_sb3_cpu"],
            ]
            for r in rows
        ],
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
