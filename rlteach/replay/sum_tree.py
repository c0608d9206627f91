r"""A vectorised sum tree (and min tree) over replay priorities.

Every internal node holds the sum of the leaves below it, so a prefix-sum
search walks one path down to a leaf and a priority change refreshes the
one path above it. The textbook tree is binary; this one has a *fan-out*
:math:`F` (32 by default, any :math:`F \ge 2` works): each node has
:math:`F` children, and the tree over :math:`N` leaves has
:math:`\lceil \log_F N \rceil` levels, 4 instead of 20 at
:math:`N = 10^6`.

Why not binary: updates and searches move a whole batch one level per
step with a handful of numpy calls, and at batch 32 each call costs about
a microsecond whatever its size, so the time is set by the number of
levels. With :math:`F = 32` a step of the descent reads all 32 children
of each of the batch's nodes and takes their running sum, 16 times the
arithmetic of a binary step but still a few microseconds, and there are
five times fewer steps.

The levels near the root have few nodes, and nothing is gained by storing
them: the tree stops at its first level with at most ``top`` nodes (4,096
by default; 992 nodes at :math:`N = 10^6`). The total is the sum of that
level, and a search starts with a binary search in its running sum, one
numpy call instead of a descent. ``SumTree(n, fanout=2, top=1)`` is the
full binary tree of the book's drawing; every choice returns the same
leaves.

Storage: level :math:`d` (level 0 is the top, the leaves are level
:math:`D`) is a numpy array whose length is a multiple of :math:`F`, so
``level.reshape(-1, F)[j]`` are the children of node :math:`j` one level
up. The levels are views into one flat array (top first), which is what
:meth:`SumTree.state_dict` saves.

A second tree of the same shape holds the minimum over positive leaves
(zero leaves count as :math:`+\infty`): prioritized replay needs
:math:`\min_j P(j)` for the largest importance weight.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from rlteach.errors import RLTeachError, require
from rlteach.replay.base import check_indices

__all__ = ["SumTree"]

_CHUNK = 4096  # leaves whose ancestors one pass of an update refreshes
_JUMP = 4096  # find starts at the deepest level with at most this many nodes


def _level_sizes(capacity: int, fanout: int) -> list[int]:
    """Lengths of the levels, root first; each below the root is padded
    to a multiple of ``fanout``."""
    sizes, nodes = [], capacity
    while nodes > 1:
        padded = -(-nodes // fanout) * fanout
        sizes.append(padded)
        nodes = padded // fanout
    return [1, *sizes[::-1]]


class SumTree:
    r"""Sums and minima of non-negative leaf priorities, batched.

    Parameters
    ----------
    capacity : int
        Number of leaves used (slots of the replay ring).
    fanout : int
        Children per node, :math:`F \ge 2` (default 32).
    top : int
        The tree keeps its levels from the first with at most ``top``
        nodes down to the leaves (1 keeps the root).

    Attributes
    ----------
    depth : int
        :math:`D`, levels below the top level (steps of a descent).
    """

    def __init__(
        self, capacity: int, fanout: int = 32, top: int = 4096
    ) -> None:
        require(
            isinstance(capacity, int | np.integer) and capacity >= 1,
            f"capacity={capacity!r} must be an integer >= 1",
        )
        require(
            isinstance(fanout, int | np.integer) and fanout >= 2,
            f"fanout={fanout!r} must be an integer >= 2",
        )
        require(
            isinstance(top, int | np.integer) and top >= 1,
            f"top={top!r} must be an integer >= 1",
        )
        self.capacity, self.fanout = int(capacity), int(fanout)
        sizes = _level_sizes(self.capacity, self.fanout)
        # keep the levels from the first with at most `top` nodes down
        sizes = sizes[max(d for d, n in enumerate(sizes) if n <= top) :]
        self.depth = len(sizes) - 1
        self.top = int(top)
        self._flat_sum = np.zeros(sum(sizes), np.float64)
        self._flat_min = np.full(sum(sizes), np.inf, np.float64)
        ends = np.cumsum(sizes)
        spans = list(zip(ends - sizes, ends, strict=True))
        self._sums = [self._flat_sum[a:b] for a, b in spans]
        self._mins = [self._flat_min[a:b] for a, b in spans]
        # the same levels as rows of F children: _sum_blocks[d][j] are the
        # children (on level d + 1) of node j of level d
        f = self.fanout
        self._sum_blocks = [s.reshape(-1, f) for s in self._sums[1:]]
        self._min_blocks = [m.reshape(-1, f) for m in self._mins[1:]]

    @property
    def total(self) -> float:
        r""":math:`\sum_i p_i`."""
        return float(self._sums[0].sum())

    @property
    def min(self) -> float:
        r""":math:`\min \{p_i : p_i > 0\}`; ``inf`` when every leaf is 0."""
        return float(self._mins[0].min())

    @property
    def nbytes(self) -> int:
        """Bytes of the two trees."""
        return int(self._flat_sum.nbytes + self._flat_min.nbytes)

    def level(self, depth: int) -> np.ndarray:
        """The sums on level ``depth`` (0 = the top); a read-only view."""
        view = self._sums[depth].view()
        view.flags.writeable = False
        return view

    def __getitem__(self, indices: Any) -> np.ndarray:
        """Leaf priorities :math:`p_i` of ``indices`` (float64)."""
        scalar = np.ndim(indices) == 0
        idx = check_indices(indices, self.capacity)
        values = self._sums[-1][idx]
        return values[0] if scalar else values

    def update(self, indices: Any, priorities: Any) -> None:
        r"""Set :math:`p_i` for a batch and refresh all their ancestors.

        A repeated index keeps its *last* priority. Each ancestor is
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
        if idx.size and not (0.0 <= p.min() and p.max() < np.inf):  # NaN too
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
        self.set_leaves(idx, p)

    def set_leaves(self, leaves: np.ndarray, p: np.ndarray) -> None:
        """:meth:`update` for distinct, valid int64 leaves (no checks)."""
        self._sums[-1][leaves] = p
        self._mins[-1][leaves] = np.where(p > 0, p, np.inf)
        # In chunks, so that a huge batch (a whole buffer) never gathers a
        # [B, F] block per level at once.
        for start in range(0, leaves.size, _CHUNK):
            self._refresh_ancestors(leaves[start : start + _CHUNK])

    def _refresh_ancestors(self, nodes: np.ndarray) -> None:
        """Recompute every ancestor of leaves ``nodes`` from its children."""
        # A parent shared by several leaves is recomputed more than once,
        # always to the same value: no need to deduplicate.
        for d in range(self.depth - 1, -1, -1):
            nodes = nodes // self.fanout  # the parents, on level d
            sums = self._sum_blocks[d].take(nodes, axis=0)  # [B, F]
            mins = self._min_blocks[d].take(nodes, axis=0)
            self._sums[d][nodes] = sums.sum(axis=1)
            self._mins[d][nodes] = mins.min(axis=1)

    def find(self, values: Any) -> np.ndarray:
        r"""Leaves whose prefix-sum interval contains each value.

        For :math:`u \in [0, \text{total})` returns the :math:`i` with
        :math:`\sum_{j<i} p_j \le u < \sum_{j \le i} p_j`, all descents of
        the batch together. A binary search in the running sum of the top
        level (the first with at most ``top`` nodes) picks the node each
        descent starts from. Below, each step reads the :math:`F` children
        of every current node, and the child is the first whose running
        sum passes :math:`u`; :math:`u` loses the mass of the children
        skipped. A value at or (by rounding) above a node's mass is pulled
        just below it, so a descent never enters a subtree of zero mass and
        a zero-priority leaf is never returned.

        Raises :class:`RLTeachError` when the tree is empty (total 0) or a
        value lies outside :math:`[0, \text{total}]` (or is NaN).
        :meth:`sample`, whose values lie inside by construction, skips
        these checks.
        """
        u = np.asarray(values, dtype=np.float64).reshape(-1)
        cum = np.cumsum(self._sums[0])
        require(
            cum[-1] > 0,
            "find on an empty sum tree (every priority is 0): set some "
            "priorities first",
        )
        # `total` and the running sum may differ by rounding: a relative
        # slack of 1e-9 lets a value equal to either pass
        top = cum[-1] * (1.0 + 1e-9)
        if u.size and not (u.min() >= 0.0 and u.max() <= top):  # NaN too
            bad = u[~((u >= 0.0) & (u <= top))][0]
            raise RLTeachError(
                f"find values must lie in [0, total] = [0, {cum[-1]!r}]; "
                f"got {bad!r}"
            )
        return self._descend(u, cum)

    def _descend(self, u: np.ndarray, cum: np.ndarray) -> np.ndarray:
        """:meth:`find` without its checks (``cum``: the top level's
        running sum)."""
        u = np.minimum(u, np.nextafter(cum[-1], 0.0))
        node = np.searchsorted(cum, u, side="right")
        u = u - np.where(node > 0, cum[node - 1], 0.0)
        rows = np.arange(u.size)
        for blocks in self._sum_blocks:
            children = blocks.take(node, axis=0)  # [B, F]
            cum = np.add.accumulate(children, axis=1)
            u = np.minimum(u, np.nextafter(cum[:, -1], 0.0))
            child = (cum > u[:, None]).argmax(axis=1)  # the first to pass u
            u -= cum[rows, child] - children[rows, child]
            node = node * self.fanout + child
        return node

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
        return self._descend(u, np.cumsum(self._sums[0]))

    def state_dict(self) -> dict[str, Any]:
        """Capacity, fan-out and the two flat trees (as tensors)."""
        return {
            "capacity": self.capacity,
            "fanout": self.fanout,
            "sum": torch.from_numpy(self._flat_sum),
            "min": torch.from_numpy(self._flat_min),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into a tree of the same shape."""
        saved = (int(state["capacity"]), int(state.get("fanout", 2)))
        require(
            saved == (self.capacity, self.fanout),
            f"saved sum tree has capacity {saved[0]} and fan-out "
            f"{saved[1]}, this one {self.capacity} and {self.fanout}",
        )
        for name, target in (("sum", self._flat_sum), ("min", self._flat_min)):
            value = state[name]
            if isinstance(value, Tensor):
                value = value.numpy()
            value = np.asarray(value, dtype=np.float64)
            require(
                value.shape == target.shape,
                f"saved sum tree array {name!r} has shape {value.shape}, "
                f"expected {target.shape}: the checkpoint does not match",
            )
            np.copyto(target, value)
