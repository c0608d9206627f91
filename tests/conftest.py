"""Test-wide settings: headless, one torch thread per pytest worker."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RLTEACH_QUIET", "1")

import torch  # noqa: E402

# pytest -n 2 runs two workers on two cores: more threads only contend.
torch.set_num_threads(1)
