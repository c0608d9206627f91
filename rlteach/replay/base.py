r"""What every replay buffer shares: the batch it returns and the ring.

A replay buffer is a ring of ``capacity`` preallocated numpy slots, one
1-step transition per slot, written in order and overwritten oldest
first. n-step targets are built at *sample time* from consecutive slots
(:mod:`rlteach.replay.nstep`), so no state is ever stored twice.

Two ages locate a slot :math:`i` in the ring. Its *age*
:math:`a_i` = ``(newest - i) % capacity`` counts the slots written after
it: a window may look only that far ahead, never across the write head.
Its *depth* ``(i - oldest) % capacity`` counts the slots written before it
that still survive: a frame history may look only that far back.

Sampling draws slots uniformly and redraws the few that are not yet
sampleable (the newest slots of an episode still running, and for frame
storage the oldest slots whose history was overwritten), all vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rlteach.errors import RLTeachError, require
from rlteach.training.checkpoint import generator_state, set_generator_state

__all__ = ["Batch", "RingReplay"]

_REDRAW_ROUNDS = 16


@dataclass
class Batch:
    r"""A mini-batch of n-step transitions.

    Attributes
    ----------
    obs : Tensor [B, ...]
        :math:`s_t`; uint8 for frames (scale inside the network), float32
        for vector observations.
    action : Tensor [B, ...]
        :math:`a_t`, in the dtype the buffer stores.
    reward : Tensor [B] float32
        :math:`R^{(n)}_t`, the discounted sum of the window's rewards.
    next_obs : Tensor [B, ...]
        :math:`s_{t+k}`, the state after the last step of the window.
    done : Tensor [B] float32
        1 iff a step of the window *terminated* (never for truncation).
    discount : Tensor [B] float32
        :math:`\gamma^k (1 - d)`: the bootstrap discount for a window of
        :math:`k \le n` steps; pass it as ``gamma`` to the targets.
    weights : Tensor [B] float32
        Importance-sampling weights (ones for uniform replay).
    indices : np.ndarray [B] int64
        The sampled slots (for ``update_priorities``).
    """

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    done: Tensor
    discount: Tensor
    weights: Tensor
    indices: np.ndarray

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def to(
        self, device: torch.device | str, non_blocking: bool = False
    ) -> Batch:
        """A copy with every tensor on ``device`` (indices stay numpy)."""
        moved = {
            f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
            for f in fields(self)
            if f.name != "indices"
        }
        return Batch(**moved, indices=self.indices)


def as_batch_tensor(array: np.ndarray) -> Tensor:
    """uint8 stays uint8 (frames); any other observation becomes float32."""
    if array.dtype == np.uint8:
        return torch.from_numpy(array)
    if array.dtype == np.float32:
        return torch.from_numpy(array)
    return torch.from_numpy(array.astype(np.float32))


def check_indices(indices: Any, capacity: int) -> np.ndarray:
    """Slot indices as a 1-D int64 array in ``[0, capacity)``."""
    idx = np.asarray(indices)
    if idx.dtype == np.bool_ or not np.issubdtype(idx.dtype, np.integer):
        raise RLTeachError(
            f"slot indices must be integers, got dtype {idx.dtype}"
        )
    idx = idx.astype(np.int64, copy=False).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= capacity):
        raise RLTeachError(
            f"slot indices must lie in [0, {capacity}), got "
            f"[{idx.min()}, {idx.max()}]"
        )
    return idx


class RingReplay:
    r"""Base of the ring buffers: sampling, masks, checkpoints, memory.

    Subclasses fill ``_arrays`` (name -> preallocated array), keep their
    ring counters in ``_scalar_names`` and implement :meth:`add`,
    :meth:`valid_at`, :meth:`gather`, :meth:`__len__` and
    ``_written_upper`` (one past the highest slot ever written).
    """

    kind = "ring"
    _scalar_names: tuple[str, ...] = ()

    def __init__(
        self,
        capacity: int,
        n_step: int,
        gamma: float,
        seed: int | np.random.SeedSequence,
    ) -> None:
        require(
            isinstance(capacity, int | np.integer) and capacity >= 2,
            f"capacity={capacity!r} must be an integer >= 2 (transitions)",
        )
        require(
            isinstance(n_step, int | np.integer) and n_step >= 1,
            f"n_step={n_step!r} must be an integer >= 1",
        )
        require(
            isinstance(gamma, int | float)
            and not isinstance(gamma, bool)
            and 0.0 <= float(gamma) <= 1.0,
            f"gamma={gamma!r} must be a float in [0, 1], such as 0.99",
        )
        self.capacity = int(capacity)
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._arrays: dict[str, np.ndarray] = {}
        self._touched = np.zeros(0, dtype=np.int64)

    # -- interface the subclasses implement ---------------------------
    def add(self, obs, action, reward, next_obs, terminated, truncated):
        raise NotImplementedError

    def valid_at(self, indices: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def gather(self, indices) -> Batch:
        raise NotImplementedError

    def __len__(self) -> int:
        raise NotImplementedError

    def _written_upper(self) -> int:
        raise NotImplementedError

    def _config(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "n_step": self.n_step,
            "gamma": self.gamma,
        }

    # -- shared --------------------------------------------------------
    @property
    def last_touched(self) -> np.ndarray:
        """Slots whose sampleability the last :meth:`add` may have changed.

        A superset: the slot written, the slots whose n-step window it
        completed and, for frame storage, the slots whose history or
        next frame it overwrote. Prioritized replay re-checks these.
        """
        return self._touched

    def valid_mask(self) -> np.ndarray:
        """Boolean [capacity]: which slots :meth:`sample` may return."""
        return self.valid_at(np.arange(self.capacity, dtype=np.int64))

    def can_sample(self, index: int) -> bool:
        """Whether slot ``index`` is sampleable now."""
        return bool(self.valid_at(check_indices([index], self.capacity))[0])

    def sample(self, batch_size: int) -> Batch:
        """Draw ``batch_size`` sampleable slots uniformly, with replacement.

        Raises
        ------
        RLTeachError
            If no slot is sampleable yet (add more transitions first).
        """
        return self.gather(self.sample_indices(batch_size))

    def sample_indices(self, batch_size: int) -> np.ndarray:
        """Uniform slot indices over the sampleable slots, with replacement.

        Draws over every written slot and redraws the unsampleable ones
        (a handful near the write head), a vectorised batch per round.
        """
        if not (isinstance(batch_size, int | np.integer) and batch_size >= 1):
            raise RLTeachError(
                f"batch_size={batch_size!r} must be an integer >= 1"
            )
        upper = self._written_upper()
        require(
            upper > 0,
            "the replay buffer is empty: add transitions before sampling",
        )
        idx = self.rng.integers(0, upper, size=int(batch_size))
        bad = np.flatnonzero(~self.valid_at(idx))
        for _ in range(_REDRAW_ROUNDS):
            if bad.size == 0:
                return idx
            idx[bad] = self.rng.integers(0, upper, size=bad.size)
            bad = bad[~self.valid_at(idx[bad])]
        if bad.size:
            pool = np.flatnonzero(self.valid_mask())
            require(
                pool.size > 0,
                f"no transition can be sampled yet ({len(self)} stored, "
                f"n_step={self.n_step}): add more steps, or end the "
                "episode, before sampling",
            )
            idx[bad] = self.rng.choice(pool, size=bad.size)
        return idx

    @property
    def nbytes(self) -> int:
        """Bytes held by the ring arrays."""
        return int(sum(a.nbytes for a in self._arrays.values()))

    def state_dict(self) -> dict[str, Any]:
        """The buffer as tensors, ints and strings (``weights_only`` safe).

        The tensors share memory with the ring (no copy of a large
        buffer): save them before adding more transitions.
        """
        return {
            "kind": self.kind,
            "config": self._config(),
            "arrays": {
                k: torch.from_numpy(v) for k, v in self._arrays.items()
            },
            "scalars": {k: getattr(self, k) for k in self._scalar_names},
            "rng": generator_state(self.rng),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into this (same-config) buffer."""
        require(
            isinstance(state, dict) and state.get("kind") == self.kind,
            f"this state is not a {self.kind} buffer state (kind="
            f"{state.get('kind') if isinstance(state, dict) else None!r})",
        )
        saved = state["config"]
        mine = self._config()
        diff = sorted(k for k in mine if saved.get(k) != mine[k])
        require(
            not diff,
            "saved replay buffer differs in "
            + ", ".join(f"{k} ({saved.get(k)!r} != {mine[k]!r})" for k in diff)
            + "; build the buffer with the saved configuration",
        )
        for name, target in self._arrays.items():
            value = state["arrays"][name]
            if isinstance(value, Tensor):
                value = value.numpy()
            value = np.asarray(value)
            require(
                value.shape == target.shape and value.dtype == target.dtype,
                f"saved replay array {name!r} is {value.shape} "
                f"{value.dtype}, expected {target.shape} {target.dtype}",
            )
            np.copyto(target, value)
        for name in self._scalar_names:
            kind = type(getattr(self, name))
            setattr(self, name, kind(state["scalars"][name]))
        set_generator_state(self.rng, state["rng"])
        self._touched = np.zeros(0, dtype=np.int64)
