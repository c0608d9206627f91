"""rlteach: the library behind a runnable textbook of model-free deep RL."""

import os

# MuJoCo picks its GL backend when it is first imported; without a display
# only EGL or OSMesa work. Choose EGL unless the user already chose, before
# anything imports mujoco. ``rlteach.render`` falls back to OSMesa and says
# what to install when neither works.
_MUJOCO_GL_FROM_USER = "MUJOCO_GL" in os.environ
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from rlteach.errors import RLTeachError  # noqa: E402

__all__ = ["RLTeachError"]
__version__ = "0.1.0"
