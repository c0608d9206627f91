r"""Noisy linear layer with factorised Gaussian noise (Fortunato et al. 2018).

Noisy nets replace epsilon-greedy exploration by noise on the weights of the
fully connected layers: the network learns how much noise each weight keeps.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from torch import nn
from torch.nn import functional as F

from rlteach.errors import require


def scale_noise(eps: torch.Tensor) -> torch.Tensor:
    r"""The noise transform :math:`f(x) = \operatorname{sgn}(x)\sqrt{|x|}`.

    Parameters
    ----------
    eps : Tensor[...]
        Standard normal draws.

    Returns
    -------
    Tensor[...]
        :math:`f(\varepsilon)`, same shape.

    Math
    ----
    :math:`f(x) = \operatorname{sgn}(x)\sqrt{|x|}` (Fortunato et al. 2018,
    section 3.1, factorised noise).

    Book: eq-noisy-linear
    """
    return eps.sign() * eps.abs().sqrt()


class NoisyLinear(nn.Module):
    r"""A linear layer whose weights carry learned factorised Gaussian noise.

    Parameters
    ----------
    in_features : int
        :math:`p`, size of each input sample.
    out_features : int
        :math:`q`, size of each output sample.
    sigma0 : float
        :math:`\sigma_0`; the noise scales start at
        :math:`\sigma_0/\sqrt{p}` (0.5 in the paper).

    Attributes
    ----------
    weight_mu, weight_sigma : Parameter[q, p]
        :math:`\mu^w` and :math:`\sigma^w`.
    bias_mu, bias_sigma : Parameter[q]
        :math:`\mu^b` and :math:`\sigma^b`.
    epsilon_in : buffer[p]
        :math:`f(\varepsilon_i)`, the transformed input noise.
    epsilon_out : buffer[q]
        :math:`f(\varepsilon_j)`, the transformed output noise; it is also
        the bias noise :math:`\varepsilon^b`.

    The noise factors are buffers: they move with ``.to()`` and are saved in
    ``state_dict()``, so a checkpoint restores the exact perturbed network.
    ``reset_noise()`` draws new factors; nothing draws them implicitly except
    the constructor. In evaluation mode (``.eval()``) the layer is the plain
    linear map with the mean weights :math:`\mu^w, \mu^b`.

    Math
    ----
    .. math::

        y = (\mu^b + \sigma^b \odot \varepsilon^b)
            + (\mu^w + \sigma^w \odot \varepsilon^w)\, x,
        \qquad
        \varepsilon^w_{ji} = f(\varepsilon_j) f(\varepsilon_i),
        \quad \varepsilon^b_j = f(\varepsilon_j),

    with :math:`\varepsilon_i, \varepsilon_j \sim \mathcal N(0, 1)` and
    :math:`f(x) = \operatorname{sgn}(x)\sqrt{|x|}`. Initialisation:
    :math:`\mu \sim U[-1/\sqrt p, 1/\sqrt p]`,
    :math:`\sigma = \sigma_0/\sqrt p` (weights and biases). The forward pass
    never forms :math:`\varepsilon^w`: it uses the rank-one identity
    :math:`(\sigma^w \odot \varepsilon_{out}\varepsilon_{in}^\top)x =
    \varepsilon_{out} \odot (\sigma^w(\varepsilon_{in} \odot x))`.
    The seed (section 2.3.4) writes :math:`W_{noisy}` for :math:`\sigma^w`
    and :math:`b_{noisy}` for :math:`\sigma^b`. (Fortunato et al. 2018,
    eq. 9 and section 3.1.)

    Book: eq-noisy-linear
    """

    def __init__(
        self, in_features: int, out_features: int, sigma0: float = 0.5
    ) -> None:
        super().__init__()
        require(
            in_features > 0 and out_features > 0,
            f"NoisyLinear needs positive sizes, got in_features="
            f"{in_features}, out_features={out_features}",
        )
        require(sigma0 >= 0, f"sigma0 must be >= 0, got {sigma0}")
        self.in_features = in_features
        self.out_features = out_features
        self.sigma0 = sigma0
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features))
        self.weight_sigma = nn.Parameter(
            torch.empty(out_features, in_features)
        )
        self.bias_mu = nn.Parameter(torch.empty(out_features))
        self.bias_sigma = nn.Parameter(torch.empty(out_features))
        self.register_buffer("epsilon_in", torch.zeros(in_features))
        self.register_buffer("epsilon_out", torch.zeros(out_features))
        self.reset_parameters()
        self.reset_noise()

    def reset_parameters(self) -> None:
        r"""Initialise :math:`\mu \sim U[\pm 1/\sqrt p]`, :math:`\sigma =
        \sigma_0/\sqrt p`."""
        bound = 1.0 / math.sqrt(self.in_features)
        with torch.no_grad():
            self.weight_mu.uniform_(-bound, bound)
            self.bias_mu.uniform_(-bound, bound)
            self.weight_sigma.fill_(self.sigma0 * bound)
            self.bias_sigma.fill_(self.sigma0 * bound)

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        r"""Draw new noise factors.

        Parameters
        ----------
        generator : torch.Generator, optional
            Source of the draws, on the layer's device; the global RNG if
            omitted. :math:`\varepsilon_{in}` (p values) is drawn first,
            then :math:`\varepsilon_{out}` (q values).
        """
        device = self.epsilon_in.device
        eps_in = torch.randn(
            self.in_features, generator=generator, device=device
        )
        eps_out = torch.randn(
            self.out_features, generator=generator, device=device
        )
        self.epsilon_in.copy_(scale_noise(eps_in))
        self.epsilon_out.copy_(scale_noise(eps_out))

    @property
    def weight_epsilon(self) -> torch.Tensor:
        r""":math:`\varepsilon^w = f(\varepsilon_{out}) f(\varepsilon_{in})^
        \top`, shape [q, p] (formed on demand, for inspection)."""
        return torch.outer(self.epsilon_out, self.epsilon_in)

    @property
    def bias_epsilon(self) -> torch.Tensor:
        r""":math:`\varepsilon^b = f(\varepsilon_{out})`, shape [q]."""
        return self.epsilon_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r"""Apply the noisy (training) or mean (evaluation) linear map.

        Parameters
        ----------
        x : Tensor[..., p]

        Returns
        -------
        Tensor[..., q]
        """
        mean = F.linear(x, self.weight_mu, self.bias_mu)
        if not self.training:
            return mean
        noise = F.linear(x * self.epsilon_in, self.weight_sigma)
        return mean + self.epsilon_out * (noise + self.bias_sigma)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, "
            f"out_features={self.out_features}, sigma0={self.sigma0}"
        )


def linear_layer(noisy: bool, sigma0: float):
    """The layer factory ``(in, out) -> module`` of a network: NoisyLinear
    with ``sigma0`` when ``noisy``, else ``nn.Linear``."""
    if noisy:
        return partial(NoisyLinear, sigma0=sigma0)
    return nn.Linear
