"""``rlteach lab``: JupyterLab on ``book/``, chapters open as notebooks.

Nothing in JupyterLab is patched. Two files in ``book/`` hold the
settings, so a plain ``jupyter lab`` started with the same environment
behaves the same:

- ``book/.jupyter/labconfig/default_setting_overrides.json`` makes
  *Jupytext Notebook* the default viewer of ``.md`` files (JupyterLab
  reads ``labconfig/`` from every folder of ``JUPYTER_CONFIG_PATH``);
- ``book/jupytext.toml`` keeps jupytext's version stamp out of the
  header, so saving an unedited chapter writes back the same bytes.

Equivalent one-liner, from the repository's root::

    JUPYTER_CONFIG_PATH=book/.jupyter jupyter lab --notebook-dir=book
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from rlteach.book import book_dir
from rlteach.errors import require

#: The folder (inside ``book/``) whose ``labconfig/`` JupyterLab reads.
CONFIG_DIR = ".jupyter"

_NEEDED = ("jupyterlab", "jupytext", "jupyterlab_myst", "ipywidgets")


def config_path(book: Path) -> Path:
    """The folder to put on ``JUPYTER_CONFIG_PATH`` for ``book``."""
    return book / CONFIG_DIR


def lab_env(book: Path, base: dict[str, str] | None = None) -> dict:
    """The server's environment (kernels inherit it): the book's
    ``labconfig`` first on ``JUPYTER_CONFIG_PATH``, and widget progress
    bars (the book build asks for text bars; a live notebook wants
    widgets)."""
    env = dict(os.environ if base is None else base)
    paths = [str(config_path(book))]
    if env.get("JUPYTER_CONFIG_PATH"):
        paths.append(env["JUPYTER_CONFIG_PATH"])
    env["JUPYTER_CONFIG_PATH"] = os.pathsep.join(paths)
    env.pop("RLTEACH_TEXT_PROGRESS", None)
    return env


def command(
    book: Path,
    port: int | None = None,
    ip: str | None = None,
    token: str | None = None,
    browser: bool = True,
    extra: Sequence[str] = (),
) -> list[str]:
    """The ``jupyter lab`` command line serving ``book``; ``extra`` are
    more JupyterLab options (``--ServerApp.allow_root=True``, ...)."""
    cmd = [
        sys.executable,
        "-m",
        "jupyterlab",
        f"--ServerApp.root_dir={book}",
    ]
    if port is not None:
        cmd.append(f"--ServerApp.port={port}")
    if ip is not None:
        cmd.append(f"--ServerApp.ip={ip}")
    if token is not None:
        cmd.append(f"--IdentityProvider.token={token}")
    if not browser:
        cmd.append("--ServerApp.open_browser=False")
    return cmd + list(extra)


def _check_installed() -> None:
    missing = [m for m in _NEEDED if importlib.util.find_spec(m) is None]
    require(
        not missing,
        f"rlteach lab needs {', '.join(missing)}: pip install -e '.[book]'",
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rlteach lab",
        description=(
            "Start JupyterLab on the book's folder. Double-click a chapter "
            "(NN_<topic>.md) to open it as a notebook; saving it writes "
            "the .md file back, unchanged unless you edited a cell. "
            "Other options go to JupyterLab as they are "
            "(e.g. --ServerApp.allow_root=True)."
        ),
    )
    p.add_argument("--port", type=int, help="port (Jupyter's default)")
    p.add_argument("--ip", help="address to listen on (localhost)")
    p.add_argument("--token", help="login token (a random one by default)")
    p.add_argument(
        "--no-browser", action="store_true", help="do not open a browser"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args, extra = _parser().parse_known_args(argv)
    if args.port is not None:
        require(
            0 < args.port < 65536,
            f"--port must be in 1..65535, got {args.port}",
        )
    _check_installed()
    book = book_dir()
    require(
        (config_path(book) / "labconfig").is_dir(),
        f"{config_path(book)}/labconfig is missing; restore it from git",
    )
    cmd = command(
        book, args.port, args.ip, args.token, not args.no_browser, extra
    )
    os.chdir(book)
    if os.name == "posix":
        # JupyterLab takes this process's place: Ctrl-C and signals reach
        # the server itself, which stops its kernels
        os.execve(cmd[0], cmd, lab_env(book))
    try:  # pragma: no cover (Windows)
        return subprocess.call(cmd, env=lab_env(book))
    except KeyboardInterrupt:  # pragma: no cover
        return 0
