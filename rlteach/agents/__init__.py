"""The agents: one module per family, each a config, an agent and train()."""

from __future__ import annotations

import importlib
from pathlib import Path

from rlteach.errors import RLTeachError
from rlteach.training.checkpoint import load_checkpoint

# algo name -> module that defines ``load(path)`` for it.
AGENT_MODULES = {
    "dqn": "rlteach.agents.dqn",
    "sac": "rlteach.agents.sac",
    "ddpg": "rlteach.agents.ddpg",
    "td3": "rlteach.agents.ddpg",
    # Stable-Baselines3's SAC, the same-settings control (its actor only)
    "sb3-sac": "rlteach.agents.sb3_sac",
}


def checkpoint_path(path: str | Path) -> Path:
    """The checkpoint of a run folder (final.pt, else last.pt), or
    ``path`` itself when it is a file."""
    path = Path(path)
    if path.is_dir():
        for name in ("final.pt", "last.pt"):
            candidate = path / "checkpoints" / name
            if candidate.exists():
                return candidate
        raise RLTeachError(
            f"{path} has no checkpoints/final.pt or checkpoints/last.pt; "
            "is it a run folder written by `rlteach train`?"
        )
    if not path.exists():
        raise RLTeachError(f"no such run folder or checkpoint: {path}")
    return path


def load_agent(path: str | Path):
    """Load any trained agent from a run folder or checkpoint file."""
    ckpt_path = checkpoint_path(path)
    algo = load_checkpoint(ckpt_path).get("algo")
    if algo not in AGENT_MODULES:
        raise RLTeachError(f"{ckpt_path}: unknown algorithm {algo!r}")
    module = importlib.import_module(AGENT_MODULES[algo])
    return module.load(ckpt_path)
