r"""Feature extractors ("torsos") that Q-networks put their heads on."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from rlteach.errors import RLTeachError, require
from rlteach.nets.mlp import mlp

INITS = ("uniform", "normal")


class NatureCNN(nn.Module):
    r"""The convolutional torso of Nature DQN (Mnih et al. 2015).

    Three convolutions, 32/64/64 channels, kernels 8/4/3, strides 4/2/1,
    each followed by ReLU, then flattened: an 84x84 input gives
    :math:`64 \cdot 7 \cdot 7 = 3136` features (``out_features``). This is
    the seed's "basic network" (section 4.1.1) without its 512-unit hidden
    layer, which belongs to the head (:class:`~rlteach.nets.QNetwork`).

    Parameters
    ----------
    in_channels : int
        Stacked frames (4).
    init : {"uniform", "normal"}
        Initialisation of the convolution layers. The seed's table has a
        yes/no "parameters initialization" row (Pong False, Boxing True)
        without saying which scheme; the book reads it as:

        - ``"uniform"`` (the seed's False): PyTorch's default for
          ``nn.Conv2d``, Kaiming-uniform weights with ``a = sqrt(5)`` and
          :math:`U[\pm 1/\sqrt{fan_{in}}]` biases.
        - ``"normal"`` (the seed's True): Kaiming-normal weights
          :math:`\mathcal N(0, 2/fan_{in})` (He et al. 2015, fan-in, ReLU
          gain) and zero biases.

        Only the convolutions are affected; the heads keep their own
        initialisation.

    Notes
    -----
    ``forward(obs)``: obs [B, in_channels, 84, 84] of raw pixel
    intensities in [0, 255] (uint8 from the replay buffer; any dtype is
    cast to float32), divided by 255 inside; returns float32 [B, 3136].
    """

    def __init__(self, in_channels: int = 4, init: str = "uniform") -> None:
        super().__init__()
        if init not in INITS:
            raise RLTeachError(
                f"unknown init {init!r} for NatureCNN; use one of "
                f"{', '.join(repr(i) for i in INITS)}"
            )
        require(
            in_channels > 0,
            f"in_channels must be positive, got {in_channels}",
        )
        self.in_channels = in_channels
        self.init = init
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        # 84 -> (84 - 8) / 4 + 1 = 20 -> (20 - 4) / 2 + 1 = 9 -> 9 - 3 + 1 = 7
        self.out_features = 64 * 7 * 7
        if init == "normal":
            for layer in self.convs:
                if isinstance(layer, nn.Conv2d):
                    nn.init.kaiming_normal_(
                        layer.weight, mode="fan_in", nonlinearity="relu"
                    )
                    nn.init.zeros_(layer.bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        r"""Map pixels [B, C, 84, 84] in [0, 255] to features [B, 3136]."""
        device = obs.device.type
        dtype = torch.float32
        if torch.is_autocast_enabled(device):
            # The convolutions would cast the scaled float32 pixels to the
            # autocast dtype anyway; scaling in bfloat16 gives the same
            # values bit for bit (each k / 255 rounds alike, k = 0..255)
            # and saves two float32 passes over the batch.
            dtype = torch.get_autocast_dtype(device)
        return self.convs(obs.to(dtype) / 255.0)


class MLPTorso(nn.Module):
    r"""A ReLU multilayer perceptron torso for vector observations.

    Parameters
    ----------
    in_dim : int
        Observation size.
    hidden : sequence of int
        Hidden widths; every layer, the last included, is followed by ReLU.
        ``out_features`` is ``hidden[-1]``.

    Notes
    -----
    ``forward(obs)``: obs [B, in_dim] (cast to float32) -> [B, hidden[-1]].
    """

    def __init__(
        self, in_dim: int, hidden: Sequence[int] = (128, 128)
    ) -> None:
        super().__init__()
        hidden = tuple(hidden)
        require(
            len(hidden) > 0,
            "MLPTorso needs at least one hidden layer, got hidden=()",
        )
        self.in_dim = in_dim
        self.hidden = hidden
        self.out_features = hidden[-1]
        self.layers = nn.Sequential(
            mlp(in_dim, hidden[-1], hidden[:-1]), nn.ReLU()
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        r"""Map observations [B, in_dim] to features [B, hidden[-1]]."""
        return self.layers(obs.float())
