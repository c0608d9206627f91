"""Kill -9 a training run at random moments (during a checkpoint write
too) and resume it: the result is bit for bit the uninterrupted run."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rlteach.training.run import read_log

COMMON = "--threads 1 --no-progress --save-replay".split()
RUNS = {
    "cartpole": "train dqn --preset cartpole --total-steps 800 "
    "--learning-starts 100 --hidden 16 --mlp-torso 16 --eval-every 400 "
    "--checkpoint-every 100 --n-step 2",
    "pendulum": "train sac --preset pendulum --total-steps 400 "
    "--learning-starts 100 --hidden 16 16 --batch-size 32 "
    "--max-episode-steps 50 --eval-every-episodes 4 --eval-episodes 1 "
    "--checkpoint-every 100",
}


def command(name: str, run_dir: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "rlteach.cli", *RUNS[name].split(), *COMMON,
        "--run-dir", str(run_dir), *extra,
    ]  # fmt: skip


def env() -> dict:
    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": root, "OMP_NUM_THREADS": "1"}


def kill_at_random(cmd: list[str], last: Path, rng: random.Random) -> bool:
    """Start ``cmd``, kill -9 it at a random moment after its first new
    checkpoint write begins; True if it finished first."""
    start = last.stat().st_mtime_ns if last.exists() else 0
    proc = subprocess.Popen(cmd, env=env(), stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        temps = (
            list(last.parent.glob(".last.pt.*"))
            if last.parent.exists()
            else []
        )
        written = last.exists() and last.stat().st_mtime_ns != start
        if temps or written:
            break
        time.sleep(0.002)
    time.sleep(rng.uniform(0.0, 0.4))
    if proc.poll() is not None:
        assert proc.returncode == 0, proc.stderr.read().decode()
        return True
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return False


def comparable(rows):
    return [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in rows]


@pytest.mark.parametrize("name", sorted(RUNS))
def test_killed_and_resumed_run_is_the_uninterrupted_run(tmp_path, name):
    rng = random.Random(name)
    full = tmp_path / "full"
    done = subprocess.run(command(name, full), env=env(), capture_output=True)
    assert done.returncode == 0, done.stderr.decode()

    part = tmp_path / "part"
    last = part / "checkpoints" / "last.pt"
    finished = kill_at_random(command(name, part), last, rng)
    kills = 0
    while not finished and kills < 3:
        kills += 1
        extra = "--resume" if last.exists() else "--overwrite"
        finished = kill_at_random(command(name, part, extra), last, rng)
    if not finished:
        done = subprocess.run(
            command(name, part, "--resume"), env=env(), capture_output=True
        )
        assert done.returncode == 0, done.stderr.decode()
    # no temporary file of a killed write survives the resumed run
    assert not list(last.parent.glob(".*"))

    assert comparable(read_log(part / "log.csv")) == comparable(
        read_log(full / "log.csv")
    )
    a = torch.load(full / "checkpoints/final.pt", weights_only=True)
    b = torch.load(part / "checkpoints/final.pt", weights_only=True)
    assert a["step"] == b["step"]
    for net, state in a["agent"].items():
        if isinstance(state, dict) and all(
            isinstance(v, torch.Tensor) for v in state.values()
        ):
            for key, value in state.items():
                assert torch.equal(value, b["agent"][net][key]), (net, key)
