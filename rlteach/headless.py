r"""Headless rendering: an offscreen OpenGL context for MuJoCo, and ffmpeg.

Rendering a MuJoCo scene needs an OpenGL context, and on a machine without a
display only two kinds work: EGL (GPU drivers or Mesa's software rasteriser)
and OSMesa (software only). MuJoCo reads ``MUJOCO_GL`` once, when it is first
imported, so ``import rlteach`` sets it to ``egl`` unless the user chose. This
module checks that the chosen backend really makes a context, falls back to
OSMesa when the user did not choose, and otherwise raises
:class:`~rlteach.errors.RLTeachError` saying what to install, instead of
MuJoCo's bare ``FatalError`` deep inside a render call.

Writing mp4 files needs an ``ffmpeg`` binary: :func:`find_ffmpeg` finds the
one shipped by ``imageio-ffmpeg`` (a pinned dependency), else a system one,
and points ``mediapy`` at it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings

import rlteach
from rlteach.errors import RLTeachError

__all__ = ["ensure_gl", "find_ffmpeg", "gl_install_hint"]

# A context is made once per process; remember which backend worked.
_GL_OK: str | None = None
_FFMPEG: str | None = None

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco/>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.render()\n"
    "r.close()\n"
)


def gl_install_hint() -> str:
    """Return what to install or set so that MuJoCo can render headless."""
    if sys.platform == "darwin":
        return (
            "On macOS set MUJOCO_GL=glfw (or MUJOCO_GL=cgl) before importing "
            "rlteach; EGL and OSMesa are Linux only."
        )
    return (
        "Install EGL (Debian/Ubuntu: apt-get install libegl1 "
        "libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6) and, for "
        "OSMesa, set MUJOCO_GL=osmesa before importing rlteach or mujoco."
    )


def _backend() -> str:
    return os.environ.get("MUJOCO_GL", "").lower().strip()


def _user_chose_backend() -> bool:
    """Whether ``MUJOCO_GL`` came from the user rather than rlteach."""
    flag = getattr(rlteach, "_MUJOCO_GL_FROM_USER", None)
    if flag is not None:
        return bool(flag)
    # rlteach only ever defaults to egl; any other value is the user's.
    return _backend() not in ("", "egl")


def _mujoco_imported() -> bool:
    return "mujoco" in sys.modules


def _probe_in_process() -> tuple[bool, str]:
    """Make a tiny offscreen context with the already-imported mujoco."""
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco/>")
        renderer = mujoco.Renderer(model, 8, 8)
        renderer.render()
        renderer.close()
    except Exception as err:  # FatalError, ImportError, RuntimeError, ...
        return False, f"{type(err).__name__}: {err}"
    return True, ""


def _probe_subprocess(backend: str) -> tuple[bool, str]:
    """Try ``backend`` in a fresh interpreter (mujoco fixes it at import)."""
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    else:
        env.pop("PYOPENGL_PLATFORM", None)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return False, f"{type(err).__name__}: {err}"
    if proc.returncode == 0:
        return True, ""
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return False, lines[-1] if lines else f"exit status {proc.returncode}"


def ensure_gl() -> str:
    r"""Check that MuJoCo can make an offscreen OpenGL context.

    Tries the backend in ``MUJOCO_GL`` (``egl`` unless the user chose). If
    it fails and the user did not choose it, tries ``osmesa`` and switches
    to it (only possible while ``mujoco`` is not yet imported: MuJoCo picks
    its backend at import time, so a fresh interpreter does the probing).
    The result is remembered for the rest of the process.

    Returns
    -------
    str
        The backend that works (``"egl"``, ``"osmesa"``, ``"glfw"``, ...).

    Raises
    ------
    RLTeachError
        When no backend works, naming what to install or set.
    """
    global _GL_OK
    if _GL_OK is not None and _GL_OK == _backend():
        return _GL_OK
    backend = _backend() or "glfw"
    if _mujoco_imported():
        ok, why = _probe_in_process()
        if ok:
            _GL_OK = _backend()
            return _GL_OK
        msg = (
            f"MuJoCo cannot make an offscreen OpenGL context with "
            f"MUJOCO_GL={backend} ({why}). {gl_install_hint()}"
        )
        if backend != "osmesa" and not _user_chose_backend():
            if _probe_subprocess("osmesa")[0]:
                msg += (
                    " OSMesa works on this machine, but mujoco is already "
                    "imported: restart Python (or the notebook kernel) with "
                    "MUJOCO_GL=osmesa set before importing rlteach."
                )
        raise RLTeachError(msg)

    ok, why = _probe_subprocess(backend)
    if ok:
        _GL_OK = _backend()
        return _GL_OK
    tried = [f"MUJOCO_GL={backend} ({why})"]
    if backend != "osmesa" and not _user_chose_backend():
        ok, why_osmesa = _probe_subprocess("osmesa")
        if ok:
            os.environ["MUJOCO_GL"] = "osmesa"
            os.environ["PYOPENGL_PLATFORM"] = "osmesa"
            warnings.warn(
                f"MUJOCO_GL={backend} cannot make an offscreen context "
                f"({why}); rendering with MUJOCO_GL=osmesa (software, "
                "slower). Install libegl1 libgl1-mesa-dri for EGL.",
                RuntimeWarning,
                stacklevel=2,
            )
            _GL_OK = "osmesa"
            return _GL_OK
        tried.append(f"MUJOCO_GL=osmesa ({why_osmesa})")
    raise RLTeachError(
        "MuJoCo cannot make an offscreen OpenGL context: tried "
        + "; ".join(tried)
        + ". "
        + gl_install_hint()
    )


def _imageio_ffmpeg_exe() -> str | None:
    """The ffmpeg binary shipped by imageio-ffmpeg, or None."""
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except (RuntimeError, OSError):
        return None
    return exe if exe and os.path.isfile(exe) else None


def find_ffmpeg() -> str:
    r"""Return the path of an ``ffmpeg`` binary and point mediapy at it.

    The binary shipped by ``imageio-ffmpeg`` comes first (it is a pinned
    dependency, so the same ffmpeg everywhere), then ``ffmpeg`` on ``PATH``.

    Returns
    -------
    str
        Absolute path of the ffmpeg executable.

    Raises
    ------
    RLTeachError
        When neither exists, saying what to install.
    """
    global _FFMPEG
    exe = _imageio_ffmpeg_exe() or shutil.which("ffmpeg")
    if exe is None:
        _FFMPEG = None
        raise RLTeachError(
            "No ffmpeg found to write videos: install it with "
            "`pip install imageio-ffmpeg==0.7.0` (or "
            "`apt-get install ffmpeg` / `brew install ffmpeg`)."
        )
    if exe != _FFMPEG:
        import mediapy

        mediapy.set_ffmpeg(exe)
        _FFMPEG = exe
    return exe
