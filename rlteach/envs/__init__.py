"""Environments: Atari with the seed's wrappers, MuJoCo, one make_env."""

from rlteach.envs.atari import (
    AgentStepLimit,
    EpisodicLife,
    FireReset,
    make_atari,
)
from rlteach.envs.make import check_box, check_discrete, is_atari, make_env
from rlteach.envs.mujoco import is_mujoco, make_mujoco, rescale_actions

__all__ = [
    "AgentStepLimit",
    "EpisodicLife",
    "FireReset",
    "check_box",
    "check_discrete",
    "is_atari",
    "is_mujoco",
    "make_atari",
    "make_env",
    "make_mujoco",
    "rescale_actions",
]
