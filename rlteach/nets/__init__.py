"""Networks: torsos, Q heads (dueling, noisy, distributional), MLPs."""

from rlteach.nets.dueling import dueling_aggregate
from rlteach.nets.mlp import mlp
from rlteach.nets.noisy import NoisyLinear, scale_noise
from rlteach.nets.qnet import QNetwork
from rlteach.nets.torsos import MLPTorso, NatureCNN

__all__ = [
    "MLPTorso",
    "NatureCNN",
    "NoisyLinear",
    "QNetwork",
    "dueling_aggregate",
    "mlp",
    "scale_noise",
]
