r"""Context managers for a network's mode during one block of code."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from torch import Tensor, nn

__all__ = ["frozen", "training_mode"]


@contextmanager
def training_mode(module: nn.Module, mode: bool) -> Iterator[nn.Module]:
    """Run a block with ``module.train(mode)``, then restore its mode.

    NoisyLinear layers act on their noise only in training mode, so acting
    greedily means evaluation mode. ``train()`` walks every submodule (some
    15 us for a policy, a fifth of acting on one observation), so the mode
    is switched only when it differs.
    """
    previous = module.training
    if previous != mode:
        module.train(mode)
    try:
        yield module
    finally:
        if previous != mode:
            module.train(previous)


@contextmanager
def frozen(parameters: Sequence[Tensor]) -> Iterator[None]:
    """Run a block with ``requires_grad`` off for ``parameters``.

    The actor steps of SAC, DDPG and TD3 backpropagate through the critics
    into the action but must not compute the critics' own gradients.
    ``Module.requires_grad_`` walks the module tree on every call; the
    agents keep their critics' parameter list and flip that (2.5 us
    instead of 34 for SAC's twin critics).
    """
    for p in parameters:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in parameters:
            p.requires_grad_(True)
