r"""A vectorised sum tree (and min tree) over replay priorities.

The tree is a flat array: node 1 is the root, node :math:`j` has
children :math:`2j` and :math:`2j + 1`, and the :math:`L` leaves (the
capacity rounded up to a power of two) sit at :math:`L, \dots, 2L - 1`.
Every internal node holds the sum of its leaves, so the root is the
total priority and a prefix-sum search costs :math:`\log_2 L` steps.
Updates and searches move a whole batch one tree level per step, a
few numpy operations each; no Python loop runs over the batch. At a
capacity of :math:`2^{20}` a step costs a few microseconds, almost all of
it numpy's fixed cost per call, so the work per batch is set by the
depth, not by the batch size; searches cross the top ten levels in one
jump (:meth:`SumTree.find`).

A second array holds the minimum over positive leaves (zero leaves count
as :math:`+\infty`): prioritized replay needs :math:`\min_j P(j)` for the
largest importance weight.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from rlteach.errors import RLTeachError, require
from rlteach.replay.base import check_indices

__all__ = ["SumTree"]

_CHUNK = 4096  # leaves whose ancestors one step of an update refreshes


class SumTree:
    r"""Sums and minima of non-negative leaf priorities, batched.

    Parameters
    ----------
    capacity : int
        Number of leaves used (slots of the replay ring).

    Attributes
    ----------
    leaves : int
        :math:`L`, ``capacity`` rounded up to a power of two.
    """

    def __init__(self, capacity: int) -> None:
        require(
            isinstance(capacity, int | np.integer) and capacity >= 1,
            f"capacity={capacity!r} must be an integer >= 1",
        )
        self.capacity = int(capacity)
        self.depth = max(int(np.ceil(np.log2(self.capacity))), 0)
        self.leaves = 1 << self.depth
        self._sum = np.zeros(2 * self.leaves, np.float64)
        self._min = np.full(2 * self.leaves, np.inf, np.float64)
        # node >> shift for shift = 1..depth: a leaf's ancestors, bottom up
        self._shifts = np.arange(1, self.depth + 1, dtype=np.int64)[:, None]
        self._jump = min(self.depth, 10)  # levels find crosses at once

    @property
    def total(self) -> float:
        r""":math:`\sum_i p_i`."""
        return float(self._sum[1])

    @property
    def min(self) -> float:
        r""":math:`\min \{p_i : p_i > 0\}`; ``inf`` when every leaf is 0."""
        return float(self._min[1])

    @property
    def nbytes(self) -> int:
        """Bytes of the two trees."""
        return int(self._sum.nbytes + self._min.nbytes)

    def __getitem__(self, indices: Any) -> np.ndarray:
        """Leaf priorities :math:`p_i` of ``indices`` (float64)."""
        scalar = np.ndim(indices) == 0
        idx = check_indices(indices, self.capacity)
        values = self._sum[idx + self.leaves]
        return values[0] if scalar else values

    def update(self, indices: Any, priorities: Any) -> None:
        r"""Set :math:`p_i` for a batch and refresh all their ancestors.

        A repeated index keeps its *last* priority. Each level is
        recomputed from its children (not patched by differences), so
        duplicates cannot double-count and no rounding error accumulates.
        """
        idx = check_indices(indices, self.capacity)
        p = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if p.size == 1 and idx.size != 1:
            p = np.full(idx.shape, p[0])
        if p.shape != idx.shape:
            raise RLTeachError(
                f"got {idx.size} indices but {p.size} priorities"
            )
        if not (np.isfinite(p).all() and (p >= 0).all()):
            raise RLTeachError(
                "priorities must be finite and >= 0 (a NaN or infinite TD "
                "error or loss reached the replay buffer)"
            )
        if idx.size == 0:
            return
        if idx.size > 1:
            # last occurrence of each index: unique over the reversed batch
            idx, first = np.unique(idx[::-1], return_index=True)
            p = p[::-1][first]
        self._set_leaves(idx + self.leaves, p)

    def _set_leaves(self, nodes: np.ndarray, p: np.ndarray) -> None:
        """:meth:`update` for distinct, valid leaf nodes (no checks)."""
        self._sum[nodes] = p
        self._min[nodes] = np.where(p > 0, p, np.inf)
        # In chunks, so that a huge batch (a whole buffer) never builds a
        # [depth, B] matrix of ancestors at once.
        for start in range(0, nodes.size, _CHUNK):
            self._refresh_ancestors(nodes[start : start + _CHUNK])

    def _refresh_ancestors(self, nodes: np.ndarray) -> None:
        """Recompute every ancestor of ``nodes`` from its two children."""
        # Row d of ``parents`` holds the ancestors d + 1 levels up. A parent
        # shared by several leaves is recomputed more than once, always to
        # the same value: no need to deduplicate the rows.
        parents = nodes >> self._shifts
        lefts = parents << 1
        rights = lefts + 1
        for node, left, right in zip(parents, lefts, rights, strict=True):
            self._sum[node] = self._sum[left] + self._sum[right]
            self._min[node] = np.minimum(self._min[left], self._min[right])

    def find(self, values: Any) -> np.ndarray:
        r"""Leaves whose prefix-sum interval contains each value.

        For :math:`u \in [0, \text{total})` returns the :math:`i` with
        :math:`\sum_{j<i} p_j \le u < \sum_{j \le i} p_j`, all descents of
        the batch together. The top levels are crossed in one jump: a
        binary search in the running sum of the :math:`2^{10}` nodes ten
        levels down (of the leaves, in a smaller tree) picks each value's
        subtree, the one ten steps of descent would reach, in two numpy
        calls. From there the descents go down one level per step. A
        descent never enters a subtree of zero mass, so a zero-priority
        leaf is never returned (even when rounding pushes :math:`u` to
        the total).
        """
        u = np.asarray(values, dtype=np.float64).reshape(-1).copy()
        first = 1 << self._jump  # nodes _jump levels down: first..2 first-1
        cum = np.cumsum(self._sum[first : 2 * first])
        # the first node whose running sum passes u; a u at the total goes
        # to the last node with mass
        j = np.searchsorted(cum, u, side="right")
        j = np.minimum(j, np.searchsorted(cum, cum[-1]))
        u -= np.where(j > 0, cum[j - 1], 0.0)
        node = first + j
        for _ in range(self.depth - self._jump):
            node <<= 1  # the left child
            left = self._sum[node]
            right = (u >= left) & (self._sum[node + 1] > 0)
            u -= left * right
            node += right
        return node - self.leaves

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        r"""Stratified proportional sample of ``batch_size`` leaves.

        The total is cut into ``batch_size`` equal segments and one value
        is drawn uniformly in each: :math:`u_b = (b + U_b)\,\text{total} /
        B`, :math:`U_b \sim \mathcal U[0, 1)`; then :meth:`find`. Each
        draw lands on leaf :math:`i` with probability :math:`p_i /
        \text{total}` averaged over the segments, with less variance than
        independent draws.
        """
        require(
            isinstance(batch_size, int | np.integer) and batch_size >= 1,
            f"batch_size={batch_size!r} must be an integer >= 1",
        )
        total = self.total
        require(
            total > 0,
            "no transition can be sampled yet (every priority is 0): add "
            "more steps, or end the episode, before sampling",
        )
        segment = total / batch_size
        u = (np.arange(batch_size) + rng.random(batch_size)) * segment
        return self.find(u)

    def state_dict(self) -> dict[str, Any]:
        """Capacity and the tree arrays (shared memory, as tensors)."""
        return {
            "capacity": self.capacity,
            "sum": torch.from_numpy(self._sum),
            "min": torch.from_numpy(self._min),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into a tree of the same capacity."""
        require(
            int(state["capacity"]) == self.capacity,
            f"saved sum tree has capacity {state['capacity']}, this one "
            f"{self.capacity}",
        )
        for name, target in (("sum", self._sum), ("min", self._min)):
            value = state[name]
            if isinstance(value, Tensor):
                value = value.numpy()
            np.copyto(target, np.asarray(value, dtype=np.float64))
