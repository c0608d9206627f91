"""Checkpoints: save atomically, load safely, say clearly what is wrong.

A checkpoint is one ``torch.save`` of a dict of tensors and plain Python
values (numbers, strings, bytes, lists, dicts; numpy arrays are stored as
tensors, since ``weights_only`` loading refuses them). Loading uses
``torch.load(weights_only=True)``, which refuses arbitrary pickled
objects: a checkpoint from the internet cannot run code on your machine.
"""

from __future__ import annotations

import io
import pickle
import random
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rlteach.errors import RLTeachError
from rlteach.training.run import (
    RunDir,
    check_resume_config,
    config_defaults,
    config_to_dict,
    truncate_log,
    write_atomic,
)

FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus a format tag) to ``path`` atomically."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save({"rlteach_format": FORMAT_VERSION, **payload}, buf)
    write_atomic(path, buf.getvalue())
    return path


def load_checkpoint(
    path: str | Path, expected_algo: str | None = None
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Raises
    ------
    RLTeachError
        When the file is missing, is not an rlteach checkpoint, is
        corrupt or truncated, or was written by another algorithm.
    """
    path = Path(path)
    if not path.is_file():
        raise RLTeachError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (
        RuntimeError,
        EOFError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
        ValueError,
        OSError,
    ) as exc:
        raise RLTeachError(
            f"{path} is not a readable rlteach checkpoint: the file is "
            f"corrupt, truncated or not a checkpoint "
            f"({type(exc).__name__}). Re-save it or pick another file."
        ) from None
    if not isinstance(payload, dict) or "rlteach_format" not in payload:
        raise RLTeachError(f"{path} is not an rlteach checkpoint")
    if payload["rlteach_format"] != FORMAT_VERSION:
        raise RLTeachError(
            f"{path} has checkpoint format {payload['rlteach_format']}; "
            f"this rlteach reads format {FORMAT_VERSION}"
        )
    algo = payload.get("algo")
    if expected_algo is not None and algo != expected_algo:
        raise RLTeachError(
            f"{path} is a {algo} checkpoint, not {expected_algo}"
        )
    return payload


#: each target network's online network, by their keys in an agent's
#: ``state_dict()`` (DQN, SAC, DDPG and TD3)
TARGET_OF = {
    "target_net": "q_net",
    "critic_target": "critic",
    "actor_target": "actor",
}


def weights_only(ckpt: dict[str, Any]) -> dict[str, Any]:
    """A final checkpoint with what acting and inspecting an agent need.

    Keeps the networks the agent acts and values with (and SAC's
    temperature), drops the optimizer states and the target networks (a
    target is a copy or an average of its online network that only
    training reads) and the noise scales of noisy layers (acting
    greedily, as evaluation does, uses their means only; loaded, their
    noise is zero). On Pong, Nature DQN's full final checkpoint is 25.8
    MiB and its weights 6.5 MiB; all5's (a noisy dueling head) 99.4 and
    12.6 MiB. The published runs in ``results/`` hold these
    (:func:`rlteach.results.publish`); the agents' ``load`` reads them
    through :func:`complete_weights_only`, and a run cannot resume from
    one.
    """
    agent = {}
    for key, value in ckpt["agent"].items():
        if key in TARGET_OF or key.endswith("optimizer"):
            continue
        if isinstance(value, dict):  # a network: noisy layers' means only
            value = {k: v for k, v in value.items() if not _noise(k)}
        agent[key] = value
    agent["weights_only"] = True
    return {**ckpt, "agent": agent}


def _noise(key: str) -> bool:
    """A NoisyLinear noise scale or noise draw (``weight_sigma``,
    ``bias_sigma``, ``epsilon_in``, ``epsilon_out``)."""
    name = key.rsplit(".", 1)[-1]
    return name.endswith("_sigma") or name in ("epsilon_in", "epsilon_out")


def complete_weights_only(
    state: dict[str, Any], fresh: dict[str, Any]
) -> dict[str, Any]:
    """The agent state a ``load_state_dict`` expects, from the state of a
    :func:`weights_only` checkpoint: each target network equal to its
    online network, each optimizer as in ``fresh`` (a new agent's own
    ``state_dict()``). A full state is returned unchanged."""
    if not state.get("weights_only"):
        return state
    out = {k: v for k, v in state.items() if k != "weights_only"}
    for key, value in fresh.items():
        if key in out and isinstance(value, dict):
            # noisy layers get zero noise: the network is its mean
            # network, the greedy policy that evaluation measures, in
            # training mode too
            # (only noise is filled: a weight that is missing still
            # fails load_state_checked)
            out[key] = {
                **{
                    k: torch.zeros_like(v)
                    for k, v in value.items()
                    if _noise(k) and k not in out[key]
                },
                **out[key],
            }
    for key, value in fresh.items():
        if key not in out:
            out[key] = out[TARGET_OF[key]] if key in TARGET_OF else value
    return out


def load_state_checked(
    module: torch.nn.Module, state: dict, what: str, path: Path | str
) -> None:
    """``module.load_state_dict(state)`` with a clear mismatch message."""
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = "; ".join(lines[1:3])[:300]
        raise RLTeachError(
            f"{path}: the saved {what} does not match this configuration "
            f"(different env, network or flags?): {detail}"
        ) from None


def rng_state() -> dict[str, Any]:
    """Python and torch global RNG states (for exact resume).

    Agents draw numpy randomness only from their own seeded Generators
    (saved with :func:`generator_state`), never from ``np.random``.
    """
    return {
        "python": repr(random.getstate()),
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    import ast

    py = ast.literal_eval(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    torch.set_rng_state(state["torch"])


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """A numpy Generator's state in a form ``weights_only`` can load."""
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": int(st["state"]["state"]).to_bytes(16, "little"),
        "inc": int(st["state"]["inc"]).to_bytes(16, "little"),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def set_generator_state(rng: np.random.Generator, saved: dict) -> None:
    """Restore a numpy Generator from :func:`generator_state`."""
    rng.bit_generator.state = {
        "bit_generator": saved["bit_generator"],
        "state": {
            "state": int.from_bytes(saved["state"], "little"),
            "inc": int.from_bytes(saved["inc"], "little"),
        },
        "has_uint32": saved["has_uint32"],
        "uinteger": saved["uinteger"],
    }


def require_trainable(ckpt: dict[str, Any], path: Path | str) -> None:
    """RLTeachError for a :func:`weights_only` checkpoint: it has no
    optimizer state and no target networks to train on from."""
    if ckpt.get("agent", {}).get("weights_only"):
        raise RLTeachError(
            f"{path} holds weights only (a published run): it can be "
            "evaluated and rendered, not resumed"
        )


class WallClock:
    """The wall time a run has cost, summed over the processes that ran it.

    A run that resumes starts a new process. Each checkpoint carries the
    seconds spent up to it (``wall_seconds``, counted from the trainer's
    start, evaluations included) and how many processes ran the run so far
    (``pieces``); a resumed run goes on counting from there. What a killed
    process ran past its last checkpoint is done again, and not counted.
    A run resumed from a checkpoint that has no ``wall_seconds`` (written
    before checkpoints carried it) has an unknown cost: None. Each
    checkpoint also carries when the first process started
    (``first_started``, seconds since the epoch; None when unknown), which
    a resumed run's config.json no longer tells.
    """

    def __init__(self) -> None:
        self._t0 = time.perf_counter()
        self.before: float | None = 0.0
        self.pieces = 1
        self.first_started: float | None = time.time()

    def carry(self, ckpt: dict[str, Any]) -> None:
        """Go on with the count of the process that saved ``ckpt``."""
        before = ckpt.get("wall_seconds")
        self.before = None if before is None else float(before)
        self.pieces = int(ckpt.get("pieces", 1)) + 1
        self.first_started = ckpt.get("first_started")

    def state(self) -> dict[str, Any]:
        """The checkpoint entries, as of now."""
        spent = None
        if self.before is not None:
            spent = self.before + time.perf_counter() - self._t0
        return {
            "wall_seconds": spent,
            "pieces": self.pieces,
            "first_started": self.first_started,
        }


@dataclass
class Resumed:
    """Where a resumed single-seed run picks up (:func:`resume_run`)."""

    step: int = 0
    episode: int = 0
    # With no saved replay, no update before this step: the replay is
    # refilled until a batch of n-step windows can be sampled.
    refill_until: int = 0
    eval_steps: list[int] = field(default_factory=list)
    eval_means: list[float] = field(default_factory=list)


def resume_run(
    run: RunDir,
    algo: str,
    cfg: Any,
    agent: Any,
    replay: Any,
    clock: WallClock | None = None,
) -> Resumed:
    """Load ``run``'s last checkpoint into ``agent`` and ``replay`` (when
    it holds the replay), restore the random generators, cut ``log.csv``
    back to the checkpoint's step, carry its wall time on in ``clock``,
    and say where the run picks up.

    The checkpoint must be ``algo``'s and written with a config that
    computes the same run (:func:`check_resume_config`).
    """
    path = run.last_checkpoint
    ckpt = load_checkpoint(path, expected_algo=algo)
    require_trainable(ckpt, path)
    step = int(ckpt["step"])
    check_resume_config(
        ckpt["config"], config_to_dict(cfg), path, step, config_defaults(cfg)
    )
    agent.load_state_dict(ckpt["agent"], path)
    set_rng_state(ckpt["rng"])
    if clock is not None:
        clock.carry(ckpt)
    resumed = Resumed(
        step=step,
        episode=int(ckpt["episode"]),
        eval_steps=list(ckpt["eval_steps"]),
        eval_means=list(ckpt["eval_means"]),
    )
    if "replay" in ckpt:
        replay.load_state_dict(ckpt["replay"])
    else:
        refill = max(cfg.learning_starts, cfg.batch_size) + cfg.n_step
        resumed.refill_until = step + refill
    truncate_log(run.log_path, step)
    return resumed
