r"""Proportional prioritized replay (Schaul et al., 2016).

Transitions are sampled in proportion to a priority derived from their
last TD error (or, under C51, their last KL loss), so the learner
revisits what it predicts worst. Sampling is no longer uniform, which
biases the expected update; importance-sampling weights, annealed to the
full correction by the end of training, remove that bias.

Priorities live in a :class:`~rlteach.replay.sum_tree.SumTree` over the
storage ring's slots. A slot that cannot be sampled (empty, its n-step
window incomplete, its frame history overwritten) has priority 0; the
moment it becomes sampleable it gets the current maximum priority, which
is also what a new transition gets, so every transition is replayed at
least once soon after it is complete.

The seed sets :math:`\omega = 0.5` in its setup (Rainbow's value) and
says 2 in its method section; ``omega`` is a required argument, and the
presets use 0.5.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from rlteach.errors import require
from rlteach.replay.base import Batch, RingReplay, check_indices
from rlteach.replay.sum_tree import SumTree

__all__ = [
    "PrioritizedReplay",
    "annealed_beta",
    "importance_weights",
    "priorities",
]


def priorities(td_errors: np.ndarray, omega: float, eps: float) -> np.ndarray:
    r"""Proportional priorities from TD errors.

    Parameters
    ----------
    td_errors : np.ndarray [B]
        :math:`\delta_i` (their magnitude is used), or per-sample losses.
    omega : float
        :math:`\omega \ge 0`, how sharply priorities favour large errors.
    eps : float
        :math:`\epsilon > 0`, keeps zero-error transitions sampleable.

    Returns
    -------
    np.ndarray [B] float64
        :math:`p_i`.

    Math
    ----
    .. math:: p_i = (|\delta_i| + \epsilon)^{\omega}, \qquad
              P(i) = p_i / \textstyle\sum_j p_j

    :math:`\delta_i` = ``td_errors``, :math:`\omega` = ``omega``,
    :math:`\epsilon` = ``eps``.

    Book: eq-per-priority
    """
    delta = np.abs(np.asarray(td_errors, dtype=np.float64))
    return (delta + eps) ** omega


def importance_weights(
    probs: np.ndarray, min_prob: float, size: int, beta: float
) -> np.ndarray:
    r"""Importance-sampling weights normalised by their maximum.

    Parameters
    ----------
    probs : np.ndarray [B]
        :math:`P(i)` of the sampled transitions.
    min_prob : float
        :math:`\min_j P(j)` over sampleable transitions, which gives the
        largest weight.
    size : int
        :math:`N`, transitions in the buffer.
    beta : float
        :math:`\beta \in [0, 1]`, 1 = full bias correction.

    Returns
    -------
    np.ndarray [B] float64
        :math:`w_i \in (0, 1]`.

    Math
    ----
    .. math:: w_i = \frac{(N P(i))^{-\beta}}{\max_j (N P(j))^{-\beta}}
                  = \left(\frac{P(i)}{\min_j P(j)}\right)^{-\beta}

    :math:`P(i)` = ``probs``, :math:`\min_j P(j)` = ``min_prob``,
    :math:`N` = ``size``, :math:`\beta` = ``beta``.

    Book: eq-per-weights
    """
    probs = np.asarray(probs, dtype=np.float64)
    w = (size * probs) ** -beta
    w_max = (size * min_prob) ** -beta
    return w / w_max


def annealed_beta(
    step: int, beta_start: float, beta_end: float, beta_steps: int
) -> float:
    r"""Linear schedule of the IS exponent: :math:`\beta_0 \to \beta_1`.

    Math
    ----
    .. math:: \beta(t) = \beta_0 + (\beta_1 - \beta_0)
              \min(1, t / T)

    :math:`t` = ``step``, :math:`T` = ``beta_steps``.
    """
    frac = min(max(step, 0) / beta_steps, 1.0)
    return float(beta_start + (beta_end - beta_start) * frac)


def _as_numpy(values: Any) -> np.ndarray:
    if isinstance(values, Tensor):
        return values.detach().to("cpu", torch.float64).numpy()
    return np.asarray(values, dtype=np.float64)


class PrioritizedReplay:
    r"""Proportional prioritized replay over a uniform or frame storage.

    Parameters
    ----------
    storage : UniformReplay or FrameReplay
        Holds the transitions and builds the n-step batches; its seeded
        generator draws the samples.
    omega : float
        Priority exponent :math:`\omega` (0 = uniform).
    beta_start, beta_end : float
        IS exponent up to step ``beta_from`` and from
        ``beta_from + beta_steps`` on.
    beta_steps : int
        Steps over which :math:`\beta` rises linearly.
    eps : float
        :math:`\epsilon` added to :math:`|\delta|`.
    beta_from : int
        Step at which the rise starts (the DQN agent passes
        ``learning_starts``, when the updates that the weights correct
        begin).

    Notes
    -----
    Same ``add`` / ``len`` / ``gather`` / ``valid_mask`` API as the
    storage; :meth:`sample` takes the training step for :math:`\beta`.
    """

    kind = "PrioritizedReplay"

    def __init__(
        self,
        storage: RingReplay,
        omega: float,
        beta_start: float,
        beta_end: float,
        beta_steps: int,
        eps: float = 1e-6,
        beta_from: int = 0,
    ) -> None:
        require(
            isinstance(storage, RingReplay),
            "storage must be a UniformReplay or FrameReplay, got "
            f"{type(storage).__name__}",
        )
        require(
            np.isfinite(omega) and omega >= 0,
            f"omega={omega!r} must be >= 0 (0.5 in the seed's setup)",
        )
        for name, b in (("beta_start", beta_start), ("beta_end", beta_end)):
            require(
                np.isfinite(b) and 0.0 <= b <= 1.0,
                f"{name}={b!r} must lie in [0, 1] (the seed anneals 0.4 -> 1)",
            )
        require(
            isinstance(beta_steps, int | np.integer) and beta_steps >= 1,
            f"beta_steps={beta_steps!r} must be an integer >= 1",
        )
        require(
            isinstance(beta_from, int | np.integer) and beta_from >= 0,
            f"beta_from={beta_from!r} must be an integer >= 0",
        )
        require(
            np.isfinite(eps) and eps > 0,
            f"eps={eps!r} must be > 0 so that no priority is 0",
        )
        self.storage = storage
        self.omega = float(omega)
        self.beta_start = float(beta_start)
        self.beta_end = float(beta_end)
        self.beta_steps = int(beta_steps)
        self.beta_from = int(beta_from)
        self.eps = float(eps)
        self.tree = SumTree(storage.capacity)
        self.max_priority = 1.0
        slots = np.arange(storage.capacity, dtype=np.int64)
        valid = storage.valid_at(slots)
        self.tree.update(slots[valid], self.max_priority)

    # -- storage API ---------------------------------------------------
    @property
    def capacity(self) -> int:
        return self.storage.capacity

    @property
    def n_step(self) -> int:
        return self.storage.n_step

    @property
    def gamma(self) -> float:
        return self.storage.gamma

    @property
    def nbytes(self) -> int:
        """Bytes of the storage ring plus the priority trees."""
        return self.storage.nbytes + self.tree.nbytes

    def __len__(self) -> int:
        return len(self.storage)

    def valid_mask(self) -> np.ndarray:
        return self.storage.valid_mask()

    def can_sample(self, index: int) -> bool:
        return self.storage.can_sample(index)

    def gather(self, indices: Any) -> Batch:
        """The storage's batch of ``indices`` (weights of one)."""
        return self.storage.gather(indices)

    def beta(self, step: int) -> float:
        r""":math:`\beta` at step ``step``: ``beta_start`` until
        ``beta_from``, then linear to ``beta_end`` over ``beta_steps``."""
        return annealed_beta(
            step - self.beta_from,
            self.beta_start,
            self.beta_end,
            self.beta_steps,
        )

    def add(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
    ) -> int:
        """Store a transition; set priorities of the slots it affected.

        The new slot and every slot that became sampleable get the
        maximum priority seen so far; slots that stopped being sampleable
        (overwritten, history cut) get 0.
        """
        slot = self.storage.add(
            obs, action, reward, next_obs, terminated, truncated
        )
        touched = self.storage.last_touched
        valid = self.storage.valid_at(touched)
        current = self.tree[touched]
        keep = valid & (current > 0) & (touched != slot)
        new = np.where(keep, current, np.where(valid, self.max_priority, 0.0))
        changed = np.flatnonzero(new != current)
        if changed.size:
            # distinct slots of the ring: the tree needs no further checks
            self.tree.set_leaves(touched[changed], new[changed])
        return slot

    def sample(self, batch_size: int, step: int) -> Batch:
        r"""A stratified proportional batch with its IS weights.

        ``batch.weights`` are :func:`importance_weights` at
        :math:`\beta` = ``beta(step)``.
        """
        idx = self.tree.sample(batch_size, self.storage.rng)
        total = self.tree.total
        probs = self.tree[idx] / total
        w = importance_weights(
            probs, self.tree.min / total, len(self.storage), self.beta(step)
        )
        batch = self.storage.gather(idx)
        batch.weights = torch.from_numpy(w.astype(np.float32))
        return batch

    def update_priorities(self, indices: Any, td_errors: Any) -> None:
        r"""Set :math:`p_i = (|\delta_i| + \epsilon)^\omega` for sampled slots.

        ``td_errors`` are :math:`|\delta_i|` or per-sample KL losses
        (numpy or torch). Slots that stopped being sampleable since they
        were drawn are skipped, so a stale index cannot revive them.
        """
        idx = check_indices(indices, self.capacity)
        err = _as_numpy(td_errors).reshape(-1)
        require(
            err.shape == idx.shape,
            f"got {idx.size} indices but {err.size} td_errors",
        )
        require(
            bool(np.all(np.isfinite(err))),
            "td_errors contain NaN or inf: the loss diverged (lower the "
            "learning rate or check the rewards)",
        )
        p = priorities(err, self.omega, self.eps)
        live = self.tree[idx] > 0
        if live.any():
            self.tree.update(idx[live], p[live])
            self.max_priority = max(self.max_priority, float(p[live].max()))

    def state_dict(self) -> dict[str, Any]:
        """Storage, tree and maximum priority (``weights_only`` safe)."""
        return {
            "kind": self.kind,
            "storage": self.storage.state_dict(),
            "tree": self.tree.state_dict(),
            "max_priority": self.max_priority,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        require(
            isinstance(state, dict) and state.get("kind") == self.kind,
            "this state is not a PrioritizedReplay state; was the buffer "
            "saved without prioritized replay?",
        )
        self.storage.load_state_dict(state["storage"])
        self.tree.load_state_dict(state["tree"])
        self.max_priority = float(state["max_priority"])
