r"""Critics and the deterministic actor for continuous actions.

SAC, DDPG and TD3 share one critic: :math:`Q_\theta(s, a)` takes the state
and the action (concatenated) through two 256-unit ReLU layers to one
value (the seed's 4.2.1). Unlike DQN's network it outputs one number per
(state, action) pair, which is why Double and Dueling DQN have no direct
counterpart here (the seed's 3.5.3).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rlteach.errors import require
from rlteach.nets.mlp import mlp
from rlteach.nets.noisy import NoisyLinear, linear_layer

__all__ = ["DeterministicActor", "QCritic", "TwinQ"]


def _reset_noise(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, NoisyLinear):
            m.reset_noise()


class QCritic(nn.Module):
    r"""One action-value network :math:`Q_\theta(s, a)`.

    Parameters
    ----------
    obs_dim, act_dim : int
        Observation size and action dimension.
    hidden : tuple of int
        Hidden layer widths (ReLU).
    noisy : bool
        Use :class:`~rlteach.nets.noisy.NoisyLinear` layers (the seed's
        3.5.3).
    sigma0 : float
        Initial noise scale of the NoisyLinear layers.

    Math
    ----
    .. math:: Q_\theta(s, a) = \mathrm{MLP}_\theta([s; a])
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...] = (256, 256),
        noisy: bool = False,
        sigma0: float = 0.5,
    ) -> None:
        super().__init__()
        require(
            obs_dim >= 1 and act_dim >= 1,
            f"obs_dim={obs_dim} and act_dim={act_dim} must be >= 1",
        )
        linear = linear_layer(noisy, sigma0)
        self.net = mlp(obs_dim + act_dim, 1, tuple(hidden), linear=linear)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        r"""``obs`` [B, obs_dim], ``action`` [B, D] -> :math:`Q` [B]."""
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)

    def reset_noise(self) -> None:
        """Redraw NoisyLinear noise (no-op when not noisy)."""
        _reset_noise(self)


class TwinQ(nn.Module):
    r"""Two independent critics :math:`Q_{\theta_1}, Q_{\theta_2}`.

    Clipped double Q (Fujimoto et al., 2018), used by SAC and TD3: targets
    and the actor loss take :math:`\min(Q_{\theta_1}, Q_{\theta_2})`, which
    counters the overestimation a single maximised critic suffers. Each
    critic has its own target network: a deep copy of a ``TwinQ`` holds
    both.

    Parameters
    ----------
    obs_dim, act_dim, hidden, noisy, sigma0
        As for :class:`QCritic`.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...] = (256, 256),
        noisy: bool = False,
        sigma0: float = 0.5,
    ) -> None:
        super().__init__()
        self.q1 = QCritic(obs_dim, act_dim, hidden, noisy, sigma0)
        self.q2 = QCritic(obs_dim, act_dim, hidden, noisy, sigma0)

    def forward(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """``obs`` [B, obs_dim], ``action`` [B, D] -> ``(q1, q2)``, [B]
        each."""
        return self.q1(obs, action), self.q2(obs, action)

    def reset_noise(self) -> None:
        """Redraw NoisyLinear noise (no-op when not noisy)."""
        _reset_noise(self)


class DeterministicActor(nn.Module):
    r"""DDPG/TD3 actor :math:`\mu_\phi(s) = \tanh(\mathrm{MLP}_\phi(s))`.

    Two 256-unit ReLU layers (the seed's 4.2.1) and a ``tanh`` output, so
    actions lie in :math:`[-1, 1]^D`, the rescaled action box.

    Parameters
    ----------
    obs_dim, act_dim : int
        Observation size and action dimension.
    hidden : tuple of int
        Hidden layer widths.
    noisy : bool
        Use NoisyLinear layers (parameter-space exploration).
    sigma0 : float
        Initial noise scale of the NoisyLinear layers.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: tuple[int, ...] = (256, 256),
        noisy: bool = False,
        sigma0: float = 0.5,
    ) -> None:
        super().__init__()
        require(
            obs_dim >= 1 and act_dim >= 1,
            f"obs_dim={obs_dim} and act_dim={act_dim} must be >= 1",
        )
        linear = linear_layer(noisy, sigma0)
        self.net = mlp(obs_dim, act_dim, tuple(hidden), linear=linear)

    def forward(self, obs: Tensor) -> Tensor:
        """``obs`` [B, obs_dim] -> action [B, D] in [-1, 1]."""
        return torch.tanh(self.net(obs))

    def reset_noise(self) -> None:
        """Redraw NoisyLinear noise (no-op when not noisy)."""
        _reset_noise(self)
