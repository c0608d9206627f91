"""Benchmark 5: prioritized replay at a capacity of one million.

Time to sample a batch of 32 proportionally to priority and then set the
32 new priorities, for

- rlteach's :class:`~rlteach.replay.sum_tree.SumTree` (vectorised: one
  numpy step per tree level for the whole batch; fan-out 32), target
  <= 100 us, and the same tree with fan-out 2 (a binary tree, 5x the
  levels);
- rlteach's :class:`~rlteach.replay.prioritized.PrioritizedReplay`
  (the tree plus importance weights, the batch gathered from storage and
  the priorities computed from TD errors);
- a sum tree walked one sample at a time in Python (the textbook loop:
  descend per sample, propagate each change up to the root);
- ``np.random.choice`` over the normalised priority vector, which costs
  O(capacity) per batch.

Also the time of one ``add`` with and without prioritization. All on the
same priorities, alternating, medians.

Usage: ``python -m benchmarks.bench_per [--quick] [--repeats N]``
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks import common
from benchmarks.cli import standalone

NAME = "per"
TARGET_US = 100.0
SIZES = {
    "tiny": dict(capacity=1 << 12, calls=20),
    "quick": dict(capacity=1_000_000, calls=200),
    "full": dict(capacity=1_000_000, calls=1000),
}
REPEATS = {"tiny": 1, "quick": 3, "full": 7}
BATCH = 32


class LoopSumTree:
    """The textbook binary sum tree: one Python descent per sample and one
    walk to the root per changed priority. Node 1 is the root, node j has
    children 2j and 2j + 1, the leaves sit at L..2L-1."""

    def __init__(self, priorities: np.ndarray) -> None:
        self.leaves = 1 << int(np.ceil(np.log2(priorities.size)))
        self.tree = np.zeros(2 * self.leaves)
        self.tree[self.leaves : self.leaves + priorities.size] = priorities
        level = self.leaves
        while level > 1:
            half = level // 2
            self.tree[half:level] = (
                self.tree[level : 2 * level : 2]
                + self.tree[level + 1 : 2 * level : 2]
            )
            level = half

    def find(self, u: float) -> int:
        node = 1
        while node < self.leaves:
            left = self.tree[2 * node]
            if u < left or self.tree[2 * node + 1] <= 0:
                node = 2 * node
            else:
                u -= left
                node = 2 * node + 1
        return node - self.leaves

    def sample(self, batch: int, rng: np.random.Generator) -> list[int]:
        segment = self.tree[1] / batch
        return [self.find((b + rng.random()) * segment) for b in range(batch)]

    def update(self, index: int, priority: float) -> None:
        node = index + self.leaves
        change = priority - self.tree[node]
        while node >= 1:
            self.tree[node] += change
            node //= 2


def filled_per(capacity: int, seed: int = 0):
    """A PrioritizedReplay over a full UniformReplay of 4-float states,
    with random priorities (filled through the public state dicts)."""
    from rlteach.replay.prioritized import PrioritizedReplay
    from rlteach.replay.uniform import UniformReplay

    rng = np.random.default_rng(seed)
    storage = UniformReplay(
        capacity, (4,), np.float32, (), np.int64, n_step=1, gamma=0.99
    )
    state = storage.state_dict()  # its arrays share the ring's memory
    arrays = state["arrays"]
    arrays["obs"].copy_(torch.randn(capacity, 4))
    arrays["next_obs"].copy_(torch.randn(capacity, 4))
    arrays["reward"].copy_(torch.randn(capacity))
    ends = torch.from_numpy(rng.random(capacity) < 1 / 200)
    arrays["terminated"].copy_(ends)
    state["scalars"] = {"_next": 0, "_size": capacity}
    storage.load_state_dict(state)
    per = PrioritizedReplay(storage, 0.5, 0.4, 1.0, 10**6)
    per.tree.update(np.arange(capacity), rng.random(capacity) + 0.01)
    per.max_priority = float(per.tree[np.arange(capacity)].max())
    return per


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    cfg = SIZES[size]
    repeats = repeats or REPEATS[size]
    capacity, calls = cfg["capacity"], cfg["calls"]
    load0, t0 = common.load_average(), time.perf_counter()
    common.set_threads(threads)
    per = filled_per(capacity)
    tree = per.tree
    rng = np.random.default_rng(1)
    prios = tree[np.arange(capacity)].copy()
    loop_tree = LoopSumTree(prios)
    td = torch.rand(BATCH)
    new_p = rng.random(BATCH) + 0.01

    def sum_tree():
        idx = tree.sample(BATCH, rng)
        tree.update(idx, new_p)

    from rlteach.replay.sum_tree import SumTree

    binary = SumTree(capacity, fanout=2)
    binary.update(np.arange(capacity), prios)

    def binary_tree():
        idx = binary.sample(BATCH, rng)
        binary.update(idx, new_p)

    def prioritized():
        batch = per.sample(BATCH, 1000)
        per.update_priorities(batch.indices, td)

    def python_loop():
        for i, p in zip(loop_tree.sample(BATCH, rng), new_p, strict=True):
            loop_tree.update(i, p)

    def choice():
        idx = rng.choice(capacity, BATCH, p=prios / prios.sum())
        prios[idx] = new_p

    o, storage = np.zeros(4, np.float32), per.storage

    def add_prioritized():
        per.add(o, 0, 0.0, o, False, True)

    def add_uniform():
        storage.add(o, 0, 0.0, o, False, True)

    heavy = max(calls // 50, 2)
    samples = common.alternate(
        {
            "sum_tree": lambda: common.per_call(sum_tree, calls),
            "binary_tree": lambda: common.per_call(binary_tree, calls),
            "prioritized": lambda: common.per_call(prioritized, calls),
            "python_loop": lambda: common.per_call(python_loop, heavy),
            "choice": lambda: common.per_call(choice, heavy),
            "add_prioritized": lambda: common.per_call(add_prioritized, calls),
            "add_uniform": lambda: common.per_call(add_uniform, calls),
        },
        rounds=repeats,
    )
    labels = {
        "sum_tree": "rlteach SumTree: sample 32 + update 32",
        "binary_tree": "the same, fan-out 2 (a binary tree)",
        "prioritized": "rlteach PrioritizedReplay: sample (gather, IS "
        "weights) + update_priorities",
        "python_loop": "Python-loop sum tree, one sample at a time",
        "choice": "np.random.choice over the priorities",
        "add_prioritized": "PrioritizedReplay.add (one transition)",
        "add_uniform": "UniformReplay.add (one transition)",
    }
    rows = []
    for key, label in labels.items():
        s = samples[key]
        base = samples["add_uniform" if key.startswith("add") else "sum_tree"]
        rows.append(
            {
                "case": label,
                "key": key,
                "us": 1e6 * common.median(s, "wall"),
                "cpu_us": 1e6 * common.median(s, "cpu"),
                "x_rlteach_tree": common.paired_ratio(s, base, "wall"),
                "samples": s,
            }
        )
    common.print_table(
        f"Prioritized replay, capacity {capacity:,} (fan-out "
        f"{tree.fanout}, {tree.depth} levels below the top), batch {BATCH}: "
        f"microseconds per call (medians of {repeats})",
        ["case", "us", "CPU us", "time / rlteach"],
        [[r["case"], r["us"], r["cpu_us"], r["x_rlteach_tree"]] for r in rows],
    )
    tree_us = rows[0]["us"]
    return common.result(
        NAME,
        settings={
            "capacity": capacity,
            "tree_fanout": tree.fanout,
            "tree_depth": tree.depth,
            "batch": BATCH,
            "size": size,
            "repeats": repeats,
            "calls_per_sample": calls,
            "threads": threads,
        },
        rows=rows,
        targets={
            "sum_tree_sample_update_us": {
                "target": f"<= {TARGET_US:.0f} us at 1M capacity",
                "measured": tree_us,
                "met": tree_us <= TARGET_US and capacity >= 1_000_000,
            }
        },
        load_before=load0,
        seconds=time.perf_counter() - t0,
    )


if __name__ == "__main__":
    standalone(run)
