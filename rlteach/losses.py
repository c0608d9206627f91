r"""Losses of the value-based and actor-critic agents.

Every function is one equation of the book: tensors in, a scalar (or a
per-sample vector) out. Regression targets are treated as constants:
each loss detaches them, so no gradient ever reaches a target network.

:func:`soft_update` and :func:`hard_update` are defined in
:mod:`rlteach.targets` and re-exported here.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from rlteach.errors import require
from rlteach.targets import _check_shape, hard_update, soft_update

__all__ = [
    "bellman_loss",
    "categorical_kl",
    "categorical_loss",
    "ddpg_actor_loss",
    "hard_update",
    "sac_actor_loss",
    "soft_update",
    "temperature_loss",
]

BELLMAN_KINDS = ("mse", "huber")


def _weighted_mean(per_sample: Tensor, weights: Tensor | None) -> Tensor:
    """Mean of ``per_sample`` [B], scaled by detached ``weights`` [B]."""
    if weights is None:
        return per_sample.mean()
    _check_shape(weights, tuple(per_sample.shape), "weights")
    return (weights.detach() * per_sample).mean()


def bellman_loss(
    q: Tensor, y: Tensor, kind: str, weights: Tensor | None = None
) -> Tensor:
    r"""Regression of :math:`Q_\theta(s, a)` on a bootstrapped target.

    ``"huber"`` is the DQN loss of Mnih et al. (2015): their "error
    clipping" to :math:`[-1, 1]` is the gradient of the Huber loss with
    threshold 1 (``smooth_l1_loss`` with ``beta=1``). ``"mse"`` is the
    plain squared error, without the 1/2 factor, so for :math:`|\delta|<1`
    its gradient is twice the Huber one.

    Parameters
    ----------
    q : Tensor [B]
        :math:`Q_\theta(s, a)` of the taken actions (carries gradient).
    y : Tensor [B]
        Targets (e.g. :func:`rlteach.targets.td_target`); detached here.
    kind : str
        ``"mse"`` or ``"huber"``.
    weights : Tensor [B], optional
        Importance-sampling weights of prioritized replay (Schaul et al.,
        2016), already normalised by their maximum; detached here.

    Returns
    -------
    Tensor []
        :math:`\frac1B \sum_i w_i \ell(\delta_i)`; :math:`w_i = 1` when
        ``weights`` is None. The weighted mean divides by :math:`B`, not
        by :math:`\sum_i w_i`: the weights are already normalised by
        their maximum.

    Math
    ----
    .. math::
        \delta_i = Q_\theta(s_i, a_i) - y_i, \qquad
        \ell_{\mathrm{mse}}(\delta) = \delta^2, \qquad
        \ell_{\mathrm{huber}}(\delta) =
        \begin{cases} \tfrac12 \delta^2 & |\delta| \le 1 \\
        |\delta| - \tfrac12 & \text{otherwise} \end{cases}

    :math:`Q_\theta(s_i, a_i)` = ``q``, :math:`y_i` = ``y``, :math:`w_i` =
    ``weights``, :math:`\ell` = ``per_sample``.

    Book: eq-bellman-loss
    """
    require(
        kind in BELLMAN_KINDS,
        f"kind={kind!r} is not a Bellman loss; use one of {BELLMAN_KINDS}",
    )
    require(q.dim() == 1, f"q must be [B], got {tuple(q.shape)}")
    _check_shape(y, tuple(q.shape), "y")
    y = y.detach()
    if kind == "mse":
        per_sample = (q - y).pow(2)
    else:
        per_sample = F.smooth_l1_loss(q, y, reduction="none", beta=1.0)
    return _weighted_mean(per_sample, weights)


def categorical_loss(
    logits: Tensor, target_probs: Tensor, weights: Tensor | None = None
) -> Tensor:
    r"""Cross-entropy loss of C51 (Bellemare, Dabney and Munos, 2017).

    Minimising the cross-entropy to the projected target
    :math:`\Phi \hat{\mathcal T} Z` has the same gradient as minimising
    the KL divergence of Algorithm 1 (they differ by the target's entropy,
    a constant).

    Parameters
    ----------
    logits : Tensor [B, N]
        Online logits of the taken actions; :math:`p_\theta = \mathrm{
        softmax}(\text{logits})`.
    target_probs : Tensor [B, N]
        Projected target :math:`m` from
        :func:`rlteach.distributional.categorical_projection`; detached.
    weights : Tensor [B], optional
        Prioritized-replay importance weights; detached.

    Returns
    -------
    Tensor []
        :math:`\frac1B \sum_i w_i H(m_i, p_\theta(s_i, a_i))`.

    Math
    ----
    .. math:: H(m, p_\theta) = -\sum_{j=1}^{N} m_j \log p_\theta^j

    :math:`m_j` = ``target_probs[:, j]``, :math:`\log p_\theta^j` =
    ``log_p[:, j]``, :math:`w_i` = ``weights``.

    Book: eq-categorical-loss
    """
    require(
        logits.dim() == 2, f"logits must be [B, N], got {tuple(logits.shape)}"
    )
    _check_shape(target_probs, tuple(logits.shape), "target_probs")
    log_p = F.log_softmax(logits, dim=1)
    per_sample = -(target_probs.detach() * log_p).sum(dim=1)
    return _weighted_mean(per_sample, weights)


def categorical_kl(logits: Tensor, target_probs: Tensor) -> Tensor:
    r"""Per-sample KL divergence :math:`D_{KL}(m \,\|\, p_\theta)`.

    Rainbow (Hessel et al., 2018) uses it as the prioritized-replay
    priority of distributional agents. :math:`0 \log 0 = 0` is handled
    (``torch.xlogy``), so zero target mass is fine.

    Parameters
    ----------
    logits : Tensor [B, N]
    target_probs : Tensor [B, N]
        Detached.

    Returns
    -------
    Tensor [B]
        Non-negative; detach it before using it as a priority.

    Math
    ----
    .. math::
        D_{KL}(m \,\|\, p_\theta) = \sum_{j} m_j (\log m_j - \log p_\theta^j)

    :math:`m` = ``target_probs``, :math:`\log p_\theta` = ``log_p``.

    Book: eq-categorical-loss
    """
    require(
        logits.dim() == 2, f"logits must be [B, N], got {tuple(logits.shape)}"
    )
    _check_shape(target_probs, tuple(logits.shape), "target_probs")
    m = target_probs.detach()
    log_p = F.log_softmax(logits, dim=1)
    return (torch.xlogy(m, m) - m * log_p).sum(dim=1)


def sac_actor_loss(
    log_pi: Tensor, q1: Tensor, q2: Tensor, alpha: float | Tensor
) -> Tensor:
    r"""SAC policy loss, reparameterised (Haarnoja et al., 2018b).

    The minimum of the two critics is used, as in that paper's
    implementation. A tensor ``alpha`` is detached: the temperature is
    trained by :func:`temperature_loss` only.

    Parameters
    ----------
    log_pi : Tensor [B]
        :math:`\log \pi_\phi(\tilde a \mid s)` of reparameterised actions
        :math:`\tilde a = f_\phi(\epsilon; s)` (carries gradient).
    q1, q2 : Tensor [B]
        Online critics :math:`Q_{\theta_i}(s, \tilde a)`.
    alpha : float or Tensor []
        Temperature :math:`\alpha`.

    Returns
    -------
    Tensor []

    Math
    ----
    .. math::
        J_\pi(\phi) = \frac1B \sum_i \Big(\alpha \log \pi_\phi(\tilde a_i
        \mid s_i) - \min_{k=1,2} Q_{\theta_k}(s_i, \tilde a_i)\Big)

    :math:`\log\pi_\phi` = ``log_pi``, :math:`Q_{\theta_k}` = ``q1``,
    ``q2``, :math:`\alpha` = ``alpha``.

    Book: eq-sac-actor-loss
    """
    require(
        log_pi.dim() == 1, f"log_pi must be [B], got {tuple(log_pi.shape)}"
    )
    _check_shape(q1, tuple(log_pi.shape), "q1")
    _check_shape(q2, tuple(log_pi.shape), "q2")
    if isinstance(alpha, Tensor):
        alpha = alpha.detach()
    else:
        require(alpha >= 0.0, f"alpha={alpha!r} must be >= 0")
    return (alpha * log_pi - torch.minimum(q1, q2)).mean()


def temperature_loss(
    log_alpha: Tensor, log_pi: Tensor, target_entropy: float
) -> Tensor:
    r"""Dual loss of SAC's learned temperature (Haarnoja et al., 2018b).

    The paper's :math:`J(\alpha)`, optimised over :math:`\log\alpha` so that
    :math:`\alpha = e^{\log\alpha}` stays positive. Its gradient is
    :math:`-\alpha\,(\bar{\mathcal H} - \mathcal H)`, with
    :math:`\mathcal H = -\frac1B\sum_i \log\pi_i`: a descent step raises
    :math:`\alpha` while the entropy is below the target and lowers it
    above.

    Parameters
    ----------
    log_alpha : Tensor []
        :math:`\log\alpha`, the trained parameter.
    log_pi : Tensor [B]
        :math:`\log\pi(a_i \mid s_i)` of fresh policy samples; detached.
    target_entropy : float
        :math:`\bar{\mathcal H}`, e.g. :math:`-\dim\mathcal A` (the seed
        report's choice: -1 per action dimension).

    Returns
    -------
    Tensor []

    Math
    ----
    .. math::
        J(\alpha) = -\frac1B \sum_i \alpha \big(\log\pi(a_i \mid s_i) +
        \bar{\mathcal H}\big)

    :math:`\alpha` = ``log_alpha.exp()``, :math:`\log\pi` = ``log_pi``,
    :math:`\bar{\mathcal H}` = ``target_entropy``.

    Book: eq-temperature-loss
    """
    require(
        isinstance(log_alpha, Tensor) and log_alpha.numel() == 1,
        "log_alpha must be a one-element tensor (a learned parameter)",
    )
    require(
        log_pi.dim() == 1, f"log_pi must be [B], got {tuple(log_pi.shape)}"
    )
    require(
        isinstance(target_entropy, int | float)
        and math.isfinite(target_entropy),
        f"target_entropy={target_entropy!r} must be a finite float, "
        "e.g. -act_dim",
    )
    alpha = log_alpha.exp().reshape(())
    return -(alpha * (log_pi + target_entropy).detach()).mean()


def ddpg_actor_loss(q: Tensor) -> Tensor:
    r"""Deterministic policy-gradient loss (Lillicrap et al., 2016).

    Minimising it follows the deterministic policy gradient of Silver et
    al. (2014), :math:`\nabla_a Q_\theta(s, a)\,\nabla_\phi \mu_\phi(s)`.

    Parameters
    ----------
    q : Tensor [B]
        :math:`Q_\theta(s_i, \mu_\phi(s_i))`, the critic at the actor's
        action (carries gradient to the actor).

    Returns
    -------
    Tensor []

    Math
    ----
    .. math:: J_\mu(\phi) = -\frac1B \sum_i Q_\theta(s_i, \mu_\phi(s_i))

    :math:`Q_\theta(s_i, \mu_\phi(s_i))` = ``q``.

    Book: eq-ddpg-actor-loss
    """
    require(q.dim() == 1, f"q must be [B], got {tuple(q.shape)}")
    return -q.mean()
