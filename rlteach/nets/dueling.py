r"""The dueling aggregator (Wang et al. 2016)."""

from __future__ import annotations

import torch

from rlteach.errors import require


def dueling_aggregate(
    value: torch.Tensor, advantage: torch.Tensor
) -> torch.Tensor:
    r"""Combine a value stream and an advantage stream into Q.

    Parameters
    ----------
    value : Tensor[B, 1] or Tensor[B, 1, N]
        :math:`V(s)`, one value per state (per atom for C51, where the
        streams carry logits).
    advantage : Tensor[B, A] or Tensor[B, A, N]
        :math:`A(s, a)`.

    Returns
    -------
    Tensor[B, A] or Tensor[B, A, N]
        :math:`Q(s, a)`, the shape of ``advantage``.

    Math
    ----
    .. math::

        Q(s, a) = V(s) + A(s, a) - \frac{1}{|\mathcal A|}
            \sum_{a'} A(s, a')

    ``value`` is :math:`V`, ``advantage`` is :math:`A`, the mean runs over
    dim 1 (actions). Identifiability: :math:`Q = V + A` alone does not
    determine the two streams, since :math:`(V + c, A - c)` gives the same
    :math:`Q` for any :math:`c`; the network could drift along that
    direction and :math:`V` would mean nothing. Subtracting the mean
    advantage pins it: the aggregated advantages have zero mean over
    actions, so :math:`\frac{1}{|\mathcal A|}\sum_a Q(s, a) = V(s)`, and
    adding a constant to :math:`A` leaves :math:`Q` unchanged. Wang et al.
    (2016, eq. 9) prefer the mean to the max of their eq. 8 because it is
    more stable (the target moves with the mean, not with the best action).
    The seed's section 2.3.2 writes the same formula with :math:`N`
    (actions) as the divisor.

    Book: eq-dueling
    """
    require(
        value.dim() == advantage.dim() and value.dim() in (2, 3),
        f"dueling_aggregate needs value [B,1] with advantage [B,A], or "
        f"value [B,1,N] with advantage [B,A,N]; got value "
        f"{tuple(value.shape)} and advantage {tuple(advantage.shape)}",
    )
    require(
        value.shape[1] == 1,
        f"value must have size 1 in dim 1, got shape {tuple(value.shape)}",
    )
    return value + advantage - advantage.mean(dim=1, keepdim=True)
