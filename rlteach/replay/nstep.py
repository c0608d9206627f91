r"""n-step windows over a replay ring, computed at sample time.

For a sampled slot :math:`i` (transition :math:`t`), the window is the
:math:`k \le n` consecutive slots :math:`i, i+1, \dots, i+k-1`, where

- :math:`k = n` when the episode runs on for :math:`n` steps, else
- :math:`k` stops at the episode's last step (terminated *or*
  truncated), and
- the window never crosses the write head: a slot whose :math:`n`
  steps (and, for frame storage, its next frame) are not all written yet
  is *incomplete* and must not be sampled.

The window's rewards and termination flags go to
:func:`rlteach.targets.nstep_return`, padded with zeros after step
:math:`k`. That function's discount is :math:`\gamma^n`; a window cut
at :math:`k < n` steps bootstraps from :math:`s_{t+k}` with
:math:`\gamma^k` instead, and a terminated window does not bootstrap, so
the discount is recomputed here from the window length:

.. math::
    \Gamma_t = \gamma^{k} \, (1 - d_t), \qquad
    d_t = \max_{j<k} \mathrm{terminated}_{t+j}

A truncated window (time limit) keeps its bootstrap: truncation is not
termination.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rlteach.targets import nstep_return

__all__ = ["Window", "nstep_targets", "nstep_window", "ring_age"]


@dataclass(frozen=True)
class Window:
    r"""The n-step windows of a batch of slots.

    Attributes
    ----------
    slots : np.ndarray [B, n] int64
        Ring slots :math:`i + j` for :math:`j < n` (modulo capacity).
    length : np.ndarray [B] int64
        :math:`k`, the number of steps used (1..n).
    complete : np.ndarray [B] bool
        Whether the window is final (episode ended within it, or all
        :math:`n` steps are written).
    rewards : np.ndarray [B, n] float32
        :math:`r_{t+j}` for :math:`j < k`, zero after.
    dones : np.ndarray [B, n] float32
        terminated flags for :math:`j < k`, zero after.
    """

    slots: np.ndarray
    length: np.ndarray
    complete: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray

    @property
    def last(self) -> np.ndarray:
        """[B] slot of the window's last step :math:`i + k - 1`."""
        rows = np.arange(self.slots.shape[0])
        return self.slots[rows, self.length - 1]


def ring_age(indices: np.ndarray, newest: int, capacity: int) -> np.ndarray:
    r"""Slots written after each slot: :math:`a_i = (\text{newest} - i)
    \bmod C`."""
    return (newest - indices) % capacity


def nstep_window(
    indices: np.ndarray,
    ages: np.ndarray,
    reward: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    n_step: int,
    lookahead: int,
) -> Window:
    r"""Gather the n-step windows of ``indices`` from the ring arrays.

    Parameters
    ----------
    indices : np.ndarray [B] int64
        Slots :math:`i`.
    ages : np.ndarray [B] int64
        :math:`a_i`, slots written after each (:func:`ring_age`).
    reward, terminated, truncated : np.ndarray [C]
        The ring's per-slot reward and end flags.
    n_step : int
        :math:`n`.
    lookahead : int
        Slots needed after a window step besides the step itself: 0 when
        each slot stores its own next state, 1 when the next state lives
        in the following slot (frame storage).

    Returns
    -------
    Window

    Math
    ----
    Step :math:`j` is reachable iff :math:`j \le a_i - \ell`
    (:math:`\ell` = ``lookahead``). With :math:`e_j` = terminated or
    truncated at :math:`i+j`, :math:`k = 1 + \min\{j : e_j\}` over
    reachable steps if any, else :math:`k = n`; the window is complete
    iff an end was found or :math:`n - 1 \le a_i - \ell`.
    """
    capacity = reward.shape[0]
    offsets = np.arange(n_step, dtype=np.int64)
    slots = (indices[:, None] + offsets) % capacity
    term = terminated[slots]
    ends = (term | truncated[slots]) & (
        offsets[None, :] <= (ages - lookahead)[:, None]
    )
    has_end = ends.any(axis=1)
    length = np.where(has_end, ends.argmax(axis=1) + 1, n_step)
    complete = has_end | (n_step - 1 <= ages - lookahead)
    used = offsets[None, :] < length[:, None]
    rewards = np.where(used, reward[slots], 0.0).astype(np.float32)
    dones = (used & term).astype(np.float32)
    return Window(slots, length.astype(np.int64), complete, rewards, dones)


def nstep_targets(
    window: Window, gamma: float
) -> tuple[Tensor, Tensor, Tensor]:
    r"""n-step return, bootstrap discount and done flag of each window.

    Parameters
    ----------
    window : Window
        From :func:`nstep_window`.
    gamma : float
        Discount :math:`\gamma`.

    Returns
    -------
    returns : Tensor [B] float32
        :math:`R^{(n)}_t = \sum_{j<k} \gamma^j r_{t+j}`.
    discount : Tensor [B] float32
        :math:`\Gamma_t = \gamma^k (1 - d_t)`.
    done : Tensor [B] float32
        :math:`d_t`, 1 iff a step of the window terminated.

    Math
    ----
    .. math::
        R^{(n)}_t = \sum_{j=0}^{k-1} \gamma^j r_{t+j}, \qquad
        \Gamma_t = \gamma^k (1 - d_t)

    :math:`r_{t+j}` = ``window.rewards[:, j]``, :math:`k` =
    ``window.length``, :math:`d_t` = ``done``. The return comes from
    :func:`rlteach.targets.nstep_return` on the zero-padded window; its
    :math:`\gamma^n` discount is replaced by :math:`\gamma^k`, so that a
    window shortened by a time limit bootstraps from the truncated state.

    Book: eq-nstep-return
    """
    rewards = torch.from_numpy(window.rewards)
    dones = torch.from_numpy(window.dones)
    returns, _ = nstep_return(rewards, dones, gamma)
    done = window.dones.max(axis=1)
    discount = (float(gamma) ** window.length.astype(np.float64)) * (
        1.0 - done
    )
    return (
        returns.to(torch.float32),
        torch.from_numpy(discount.astype(np.float32)),
        torch.from_numpy(done.astype(np.float32)),
    )
