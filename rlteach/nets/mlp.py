r"""A multilayer-perceptron builder shared by every network in the book."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import pairwise

from torch import nn

from rlteach.errors import require


def mlp(
    in_dim: int,
    out_dim: int,
    hidden: Sequence[int],
    activation: Callable[[], nn.Module] = nn.ReLU,
    linear: Callable[[int, int], nn.Module] = nn.Linear,
) -> nn.Sequential:
    r"""Build ``linear -> activation -> ... -> linear``.

    Parameters
    ----------
    in_dim : int
        Input features.
    out_dim : int
        Output features; the last layer has no activation.
    hidden : sequence of int
        Widths of the hidden layers, in order; ``()`` gives one linear map.
    activation : callable returning nn.Module
        Built once after every hidden layer (``nn.ReLU`` by default).
    linear : callable ``(in, out) -> nn.Module``
        Layer factory, e.g. ``functools.partial(NoisyLinear, sigma0=0.5)``
        for a noisy network.

    Returns
    -------
    nn.Sequential
        Input [..., in_dim] to output [..., out_dim].

    Examples
    --------
    >>> mlp(4, 2, (64, 64))  # doctest: +NORMALIZE_WHITESPACE
    Sequential(
      (0): Linear(in_features=4, out_features=64, bias=True)
      (1): ReLU()
      (2): Linear(in_features=64, out_features=64, bias=True)
      (3): ReLU()
      (4): Linear(in_features=64, out_features=2, bias=True)
    )
    """
    sizes = [in_dim, *hidden, out_dim]
    require(
        all(int(s) == s and s > 0 for s in sizes),
        f"mlp sizes must be positive integers, got in_dim={in_dim}, "
        f"hidden={tuple(hidden)}, out_dim={out_dim}",
    )
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(pairwise(sizes)):
        layers.append(linear(int(fan_in), int(fan_out)))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)
