"""Benchmark 6: the C51 projection, vectorised against a naive loop.

:func:`rlteach.distributional.categorical_projection` on a batch of 32
distributions over 51 atoms (the Pong preset's C51), against the same
projection written as Bellemare et al.'s Algorithm 1, one sample and one
atom at a time in Python. Both give the same result (checked); the table
reports microseconds per batch.

Usage: ``python -m benchmarks.bench_c51 [--quick] [--repeats N]``
"""

from __future__ import annotations

import math
import time

import torch

from benchmarks import common
from benchmarks.cli import standalone

NAME = "c51"
BATCH, ATOMS = 32, 51
SIZES = {"tiny": 5, "quick": 200, "full": 2000}
REPEATS = {"tiny": 1, "quick": 3, "full": 7}


def naive_projection(next_probs, rewards, dones, discounts, z) -> list:
    """Algorithm 1 with loops, on Python floats; mass at l == u kept."""
    n, v_min, v_max = len(z), z[0], z[-1]
    dz = (v_max - v_min) / (n - 1)
    out = []
    for b in range(len(rewards)):
        m = [0.0] * n
        for j in range(n):
            tz = rewards[b] + (1.0 - dones[b]) * discounts[b] * z[j]
            tz = min(max(tz, v_min), v_max)
            pos = (tz - v_min) / dz
            lo, hi = math.floor(pos), math.ceil(pos)
            p = next_probs[b][j]
            if lo == hi:
                m[lo] += p
            else:
                m[lo] += p * (hi - pos)
                m[hi] += p * (pos - lo)
        out.append(m)
    return out


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    from rlteach import distributional

    calls = SIZES[size]
    repeats = repeats or REPEATS[size]
    load0, t0 = common.load_average(), time.perf_counter()
    common.set_threads(threads)
    g = torch.Generator().manual_seed(0)
    z = distributional.support(-10.0, 10.0, ATOMS)
    probs = torch.softmax(torch.randn(BATCH, ATOMS, generator=g), dim=1)
    rewards = torch.randint(-1, 2, (BATCH,), generator=g).float()
    dones = (torch.rand(BATCH, generator=g) < 0.1).float()
    discounts = torch.full((BATCH,), 0.99**3)
    args = (probs, rewards, dones, discounts, z)
    lists = [a.tolist() for a in args]

    def vectorised():
        distributional.categorical_projection(*args)

    def naive():
        naive_projection(*lists)

    same = torch.allclose(
        distributional.categorical_projection(*args),
        torch.tensor(naive_projection(*lists)),
        atol=1e-5,
    )
    samples = common.alternate(
        {
            "rlteach": lambda: common.per_call(vectorised, calls),
            "naive": lambda: common.per_call(naive, max(calls // 20, 2)),
        },
        rounds=repeats,
    )
    rows = [
        {
            "case": label,
            "us": 1e6 * common.median(samples[key], "wall"),
            "cpu_us": 1e6 * common.median(samples[key], "cpu"),
            "x_rlteach": common.paired_ratio(
                samples[key], samples["rlteach"], "wall"
            ),
            "samples": samples[key],
        }
        for key, label in (
            ("rlteach", "rlteach categorical_projection (torch)"),
            ("naive", "naive loop (Algorithm 1, Python floats)"),
        )
    ]
    common.print_table(
        f"C51 projection, batch {BATCH} x {ATOMS} atoms: microseconds per "
        f"batch (medians of {repeats}; results equal: {same})",
        ["case", "us", "CPU us", "time / rlteach"],
        [[r["case"], r["us"], r["cpu_us"], r["x_rlteach"]] for r in rows],
    )
    return common.result(
        NAME,
        settings={
            "batch": BATCH,
            "atoms": ATOMS,
            "size": size,
            "repeats": repeats,
            "calls_per_sample": calls,
            "threads": threads,
            "results_equal": same,
        },
        rows=rows,
        load_before=load0,
        seconds=time.perf_counter() - t0,
    )


if __name__ == "__main__":
    standalone(run)
