r"""Uniform experience replay for vector observations.

Each slot stores one 1-step transition :math:`(s_t, a_t, r_t, s_{t+1},
\text{terminated}_t, \text{truncated}_t)`, with its own next state: vector
states are small, and a stored :math:`s_{t+1}` keeps the final state of
every episode (needed to bootstrap after a time limit) without special
cases. n-step windows are assembled at sample time
(:mod:`rlteach.replay.nstep`), so :math:`s_{t+n}` is read from the slot of
step :math:`t+n-1`, never stored again.

Slots must be added in the order the environment produced them, one
environment at a time, with the episode's last step flagged terminated or
truncated. With ``n_step > 1`` the buffer checks that each transition
continues the previous one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rlteach.errors import RLTeachError, require
from rlteach.replay.base import (
    Batch,
    RingReplay,
    as_batch_tensor,
    check_indices,
)
from rlteach.replay.nstep import nstep_targets, nstep_window, ring_age

__all__ = ["UniformReplay"]


class UniformReplay(RingReplay):
    r"""A ring of 1-step transitions sampled uniformly with n-step targets.

    Parameters
    ----------
    capacity : int
        Number of transitions kept; the oldest is overwritten first.
    obs_shape : tuple of int
        Shape of one observation.
    obs_dtype : numpy dtype
        Storage dtype (batches return uint8 as is, anything else float32).
    action_shape : tuple of int
        ``()`` for discrete actions, ``(D,)`` for continuous ones.
    action_dtype : numpy dtype
        Storage (and batch) dtype of actions.
    n_step : int
        :math:`n`, steps per return (1 for one-step TD).
    gamma : float
        :math:`\gamma`, used for the n-step return and discount.
    seed : int or numpy.random.SeedSequence
        Seed of the sampling generator (the agents pass their run's
        replay stream, :func:`~rlteach.training.seeding.seed_streams`).

    Notes
    -----
    A slot is sampleable once its n-step window is final: the newest
    :math:`n-1` slots of an episode still running are not (their windows
    would need steps not yet taken), all others are.
    """

    kind = "UniformReplay"
    _scalar_names = ("_next", "_size")

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        obs_dtype: Any,
        action_shape: tuple[int, ...],
        action_dtype: Any,
        n_step: int = 1,
        gamma: float = 0.99,
        seed: int | np.random.SeedSequence = 0,
    ) -> None:
        super().__init__(capacity, n_step, gamma, seed)
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.action_shape = tuple(int(d) for d in action_shape)
        self.obs_dtype = np.dtype(obs_dtype)
        self.action_dtype = np.dtype(action_dtype)
        c = self.capacity
        self.obs = np.zeros((c, *self.obs_shape), self.obs_dtype)
        self.next_obs = np.zeros((c, *self.obs_shape), self.obs_dtype)
        self.action = np.zeros((c, *self.action_shape), self.action_dtype)
        self.reward = np.zeros(c, np.float32)
        self.terminated = np.zeros(c, np.bool_)
        self.truncated = np.zeros(c, np.bool_)
        self._arrays = {
            "obs": self.obs,
            "next_obs": self.next_obs,
            "action": self.action,
            "reward": self.reward,
            "terminated": self.terminated,
            "truncated": self.truncated,
        }
        self._next = 0
        self._size = 0

    def _config(self) -> dict[str, Any]:
        return {
            **super()._config(),
            "obs_shape": list(self.obs_shape),
            "obs_dtype": self.obs_dtype.str,
            "action_shape": list(self.action_shape),
            "action_dtype": self.action_dtype.str,
        }

    def __len__(self) -> int:
        """Transitions stored (sampleable or not yet)."""
        return self._size

    def _written_upper(self) -> int:
        return self._size

    @property
    def newest(self) -> int:
        """Slot of the newest transition (-1 when empty)."""
        return (self._next - 1) % self.capacity if self._size else -1

    def add(
        self,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
    ) -> int:
        """Store one transition; return its slot.

        Raises
        ------
        RLTeachError
            On a wrong shape, or (``n_step > 1``) when ``obs`` does not
            continue the previous transition of a running episode.
        """
        obs = np.asarray(obs, dtype=self.obs_dtype)
        next_obs = np.asarray(next_obs, dtype=self.obs_dtype)
        action = np.asarray(action, dtype=self.action_dtype)
        if obs.shape != self.obs_shape or next_obs.shape != self.obs_shape:
            raise RLTeachError(
                f"obs/next_obs have shapes {obs.shape}/{next_obs.shape}, "
                f"expected {self.obs_shape} (one unbatched transition)"
            )
        if action.shape != self.action_shape:
            raise RLTeachError(
                f"action has shape {action.shape}, expected "
                f"{self.action_shape}"
            )
        prev = self.newest
        if (
            self.n_step > 1
            and prev >= 0
            and not (self.terminated[prev] or self.truncated[prev])
        ):
            require(
                np.array_equal(obs, self.next_obs[prev], equal_nan=True),
                "obs does not continue the previous transition (it differs "
                "from that step's next_obs): add steps in order, one env "
                "at a time, and flag an episode's last step terminated or "
                "truncated",
            )
        s = self._next
        self.obs[s] = obs
        self.next_obs[s] = next_obs
        self.action[s] = action
        self.reward[s] = float(reward)
        self.terminated[s] = bool(terminated)
        self.truncated[s] = bool(truncated)
        self._next = (s + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)
        back = np.arange(self.n_step, dtype=np.int64)
        self._touched = (s - back) % self.capacity
        if self.n_step > self.capacity:
            self._touched = np.unique(self._touched)
        return s

    def _window(self, idx: np.ndarray):
        ages = ring_age(idx, self.newest, self.capacity)
        return nstep_window(
            idx,
            ages,
            self.reward,
            self.terminated,
            self.truncated,
            self.n_step,
            lookahead=0,
        )

    def valid_at(self, indices: np.ndarray) -> np.ndarray:
        """Boolean [B]: which of ``indices`` are sampleable now."""
        idx = check_indices(indices, self.capacity)
        if self._size == 0:
            return np.zeros(idx.shape, np.bool_)
        if self.n_step == 1:  # a one-step window is always final
            return idx < self._size
        return (idx < self._size) & self._window(idx).complete

    def gather(self, indices: Any) -> Batch:
        """The n-step batch of the given sampleable slots.

        Raises
        ------
        RLTeachError
            If a slot is empty or its n-step window is not final yet.
        """
        idx = check_indices(indices, self.capacity)
        require(self._size > 0, "the replay buffer is empty")
        w = self._window(idx)
        ok = (idx < self._size) & w.complete
        if not ok.all():
            raise RLTeachError(
                f"slots {idx[~ok][:5].tolist()} cannot be sampled yet "
                "(empty or n-step window incomplete); see valid_mask()"
            )
        returns, discount, done = nstep_targets(w, self.gamma)
        return Batch(
            obs=as_batch_tensor(self.obs[idx]),
            action=torch.from_numpy(self.action[idx]),
            reward=returns,
            next_obs=as_batch_tensor(self.next_obs[w.last]),
            done=done,
            discount=discount,
            weights=torch.ones(idx.shape[0], dtype=torch.float32),
            indices=idx,
        )
