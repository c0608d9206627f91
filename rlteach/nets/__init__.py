"""Networks: torsos, Q heads (dueling, noisy, distributional), MLPs,
and the actor-critic networks of SAC, DDPG and TD3."""

from rlteach.nets.critics import DeterministicActor, QCritic, TwinQ
from rlteach.nets.dueling import dueling_aggregate
from rlteach.nets.gaussian import (
    SquashedGaussianPolicy,
    squashed_gaussian_log_prob,
)
from rlteach.nets.mlp import mlp
from rlteach.nets.noisy import NoisyLinear, scale_noise
from rlteach.nets.qnet import QNetwork
from rlteach.nets.torsos import MLPTorso, NatureCNN

__all__ = [
    "DeterministicActor",
    "MLPTorso",
    "NatureCNN",
    "NoisyLinear",
    "QCritic",
    "QNetwork",
    "SquashedGaussianPolicy",
    "TwinQ",
    "dueling_aggregate",
    "mlp",
    "scale_noise",
    "squashed_gaussian_log_prob",
]
