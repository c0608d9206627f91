r"""Categorical (C51) distributional RL: the support and its projection.

Bellemare, Dabney and Munos (2017), "A Distributional Perspective on
Reinforcement Learning". A return distribution is a probability vector
over ``N`` evenly spaced atoms :math:`z_1 < \dots < z_N`; the distributional
Bellman target :math:`r + \gamma z` falls between atoms and is projected
back onto them.
"""

from __future__ import annotations

import math
import weakref

import torch
from torch import Tensor

from rlteach.errors import RLTeachError, require
from rlteach.targets import _check_gamma, _check_shape

__all__ = ["categorical_projection", "support"]

# The last support found valid and its version counter: agents pass the
# same tensor at every update, so the check runs once, not per batch.
_valid_support: tuple[weakref.ref, int] | None = None


def _check_support(z: Tensor) -> None:
    """Refuse a support that is not [N >= 2], finite, increasing and
    evenly spaced (what the projection's index arithmetic assumes)."""
    global _valid_support
    seen = _valid_support
    if seen is not None and seen[0]() is z and seen[1] == z._version:
        return
    require(
        z.dim() == 1 and z.shape[0] >= 2,
        f"support must be [N] with N >= 2, got {tuple(z.shape)}",
    )
    with torch.no_grad():
        gaps = z[1:] - z[:-1]
        step = (z[-1] - z[0]) / (z.shape[0] - 1)
        ok = torch.isfinite(z).all() & (step > 0)
        ok &= ((gaps - step).abs() <= 1e-3 * step.abs()).all()
    if not bool(ok):
        atoms = ", ".join(f"{v:.4g}" for v in z[:8].tolist())
        raise RLTeachError(
            "support must be finite, increasing and evenly spaced, as "
            f"support(v_min, v_max, n_atoms) makes it; got [{atoms}"
            + (", ...]" if z.shape[0] > 8 else "]")
        )
    _valid_support = (weakref.ref(z), z._version)


def support(v_min: float, v_max: float, n_atoms: int) -> Tensor:
    r"""The fixed, evenly spaced C51 support (float32).

    Parameters
    ----------
    v_min, v_max : float
        Smallest and largest atom, :math:`V_{\min} < V_{\max}` (-10 and 10
        in the seed report and the paper).
    n_atoms : int
        :math:`N \ge 2` (51 in the paper, hence "C51").

    Returns
    -------
    Tensor [N]
        :math:`z`.

    Math
    ----
    .. math::
        z_i = V_{\min} + i\,\Delta z, \quad i = 0, \dots, N - 1, \qquad
        \Delta z = \frac{V_{\max} - V_{\min}}{N - 1}

    :math:`V_{\min}` = ``v_min``, :math:`V_{\max}` = ``v_max``, :math:`N` =
    ``n_atoms``; the paper counts atoms from 1.

    Book: eq-c51-projection
    """
    require(
        isinstance(n_atoms, int) and not isinstance(n_atoms, bool),
        f"n_atoms must be an int, got {type(n_atoms).__name__}",
    )
    require(n_atoms >= 2, f"n_atoms={n_atoms} must be >= 2 (e.g. 51)")
    require(
        math.isfinite(v_min) and math.isfinite(v_max) and v_min < v_max,
        f"need finite v_min < v_max, got v_min={v_min!r}, v_max={v_max!r}",
    )
    return torch.linspace(v_min, v_max, n_atoms, dtype=torch.float32)


def categorical_projection(
    next_probs: Tensor,
    rewards: Tensor,
    dones: Tensor,
    discounts: float | Tensor,
    support: Tensor,
) -> Tensor:
    r"""Project the distributional Bellman target onto the support.

    Bellemare et al. (2017), Algorithm 1, vectorised over the batch. Each
    target atom :math:`\hat{\mathcal T} z_j` is clipped to
    :math:`[V_{\min}, V_{\max}]` and its mass split between the two
    nearest atoms in proportion to closeness. When it lands exactly on an
    atom (:math:`l = u`) all its mass goes to that atom; Algorithm 1 as
    printed, with weights :math:`u - b` and :math:`b - l`, loses that
    mass. Terminal transitions collapse onto the (clipped) reward.

    Parameters
    ----------
    next_probs : Tensor [B, N]
        :math:`p_{\bar\theta}(s', a^*)`, the target network's distribution
        at the greedy next action; rows sum to 1.
    rewards : Tensor [B]
        Reward, or n-step return.
    dones : Tensor [B]
        Terminated flags (never truncation: a truncated transition keeps
        its bootstrap).
    discounts : float or Tensor [B]
        :math:`\gamma`, or the per-sample :math:`\gamma^k` of n-step
        windows.
    support : Tensor [N]
        Evenly spaced, increasing atoms from :func:`support` (anything else
        raises :class:`~rlteach.errors.RLTeachError`).

    Returns
    -------
    Tensor [B, N]
        :math:`(\Phi \hat{\mathcal T} Z)`: non-negative rows with the same
        total mass as ``next_probs``.

    Math
    ----
    .. math::
        \hat{\mathcal T} z_j = \operatorname{clip}\big(r + \gamma (1 - d)
        z_j, V_{\min}, V_{\max}\big), \qquad
        b_j = \frac{\hat{\mathcal T} z_j - V_{\min}}{\Delta z}, \\
        l_j = \lfloor b_j \rfloor, \quad u_j = \lceil b_j \rceil, \qquad
        m_{l_j} \mathrel{+}= p_j (1 + l_j - b_j), \quad
        m_{u_j} \mathrel{+}= p_j (b_j - l_j)

    :math:`p_j` = ``next_probs[:, j]``, :math:`r` = ``rewards``, :math:`d`
    = ``dones``, :math:`\gamma` = ``discounts``, :math:`z` = ``support``,
    :math:`\hat{\mathcal T} z` = ``tz``, :math:`b, l, u` = ``b, l, u``,
    :math:`m` = the result. The weight :math:`1 + l - b` equals the
    paper's :math:`u - b` when :math:`u = l + 1`, and is 1 when
    :math:`l = u`.

    Book: eq-c51-projection
    """
    _check_support(support)
    batch, n = next_probs.shape[0], support.shape[0]
    _check_shape(next_probs, (batch, n), "next_probs")
    _check_shape(rewards, (batch,), "rewards")
    _check_shape(dones, (batch,), "dones")
    _check_gamma(discounts, batch, "discounts")
    v_min, v_max = support[0], support[-1]
    delta_z = (v_max - v_min) / (n - 1)
    if isinstance(discounts, Tensor) and discounts.dim() == 1:
        discounts = discounts.unsqueeze(1)
    not_done = (1.0 - dones.to(next_probs.dtype)).unsqueeze(1)
    tz = rewards.unsqueeze(1) + discounts * not_done * support.unsqueeze(0)
    tz = tz.clamp(v_min, v_max)
    b = ((tz - v_min) / delta_z).clamp(0, n - 1)  # rounding can pass N-1
    l, u = b.floor(), b.ceil()
    offset = (torch.arange(batch, device=b.device) * n).unsqueeze(1)
    m = torch.zeros(batch * n, dtype=next_probs.dtype, device=b.device)
    m.index_add_(
        0, (l.long() + offset).view(-1), (next_probs * (1 + l - b)).view(-1)
    )
    m.index_add_(
        0, (u.long() + offset).view(-1), (next_probs * (b - l)).view(-1)
    )
    return m.view(batch, n)
