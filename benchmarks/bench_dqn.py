"""Benchmark 2: DQN training speed on Pong, rlteach against Stable-Baselines3.

The seed's Pong preset (batch 32, one gradient step per env step, Adam
at 1e-3 with eps 1.5e-4, target copy every 1000 steps, Huber loss,
gradient norm 10) on PongNoFrameskip-v4 with the seed's wrappers, both
sides on the same env, in this process, alternating run by run, at the
same torch thread count. Two rlteach configurations: Nature DQN, and all
six extensions on (Rainbow); SB3's nearest equivalents are its DQN and
its DQN with 3-step returns (SB3 has no Double, Dueling, Noisy,
Prioritized or C51). Target: rlteach >= 2x SB3's env steps/s.

Usage: ``python -m benchmarks.bench_dqn [--quick] [--repeats N]``
"""

from __future__ import annotations

import time

from benchmarks import common, loops
from benchmarks.cli import standalone

NAME = "dqn"
SIZES = {
    "tiny": loops.LoopSize(learning_starts=40, warmup=2, steps=6),
    "quick": loops.LoopSize(learning_starts=400, warmup=10, steps=40),
    "full": loops.LoopSize(learning_starts=1000, warmup=30, steps=150),
}
REPEATS = {"tiny": 1, "quick": 1, "full": 3}
TARGET = 2.0
PAIRS = (  # (rlteach variant, its SB3 equivalent, SB3 label)
    ("nature", "nature", "SB3 DQN"),
    ("rainbow", "nstep-3", "SB3 DQN, n_steps=3"),
)


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    loop = SIZES[size]
    repeats = repeats or REPEATS[size]
    load0, t0 = common.load_average(), time.perf_counter()
    common.set_threads(threads)
    cases = {}
    for variant, sb3_variant, _ in PAIRS:
        cases[f"rlteach-{variant}"] = lambda v=variant: loops.rlteach_dqn(
            loop, v, 0, threads
        )
        cases[f"sb3-{variant}"] = lambda v=sb3_variant: loops.sb3_dqn(
            loop, v, 0, threads
        )
    samples = common.alternate(cases, rounds=repeats, warmup=0)
    rows, targets = [], {}
    for variant, _, sb3_label in PAIRS:
        pair, ratio = common.speed_rows(
            (f"rlteach DQN {variant}", samples[f"rlteach-{variant}"]),
            (sb3_label, samples[f"sb3-{variant}"]),
            variant=variant,
        )
        rows += pair
        targets[f"dqn_{variant}_vs_sb3"] = {
            "target": f">= {TARGET}x SB3 steps/s",
            "measured": ratio,
            "met": ratio >= TARGET,
        }
    common.print_speed_table(
        f"DQN Pong preset, {loops.DQN_ENV}: training env steps/s "
        f"(medians of {repeats}; {threads} torch thread(s))",
        rows,
    )
    return common.result(
        NAME,
        settings={
            "env_id": loops.DQN_ENV,
            "preset": "pong",
            "variants": [p[0] for p in PAIRS],
            "size": size,
            "repeats": repeats,
            "threads": threads,
            "learning_starts": loop.learning_starts,
            "untimed_training_steps": loop.warmup,
            "timed_steps": loop.steps,
            "epsilon": 0.02,
        },
        rows=rows,
        targets=targets,
        load_before=load0,
        seconds=time.perf_counter() - t0,
    )


if __name__ == "__main__":
    standalone(run)
