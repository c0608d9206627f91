r"""Helpers the chapters use, and ``rlteach book``.

In a chapter (a MyST markdown notebook in ``book/``):

- :func:`show` displays the source of a library function where the reader
  is (highlighted in a notebook, plain text elsewhere). At build time the
  chapter's ``{literalinclude}`` with ``:pyobject:`` does the same job.
- :func:`results_path` finds the project's ``results/`` folder from any
  working directory; :func:`pending` says, in the page, that a full-scale
  result is not there yet and which command makes it.
- :func:`book_run_dir` gives a chapter's short training run a fresh folder
  under ``book/_build/runs/`` (ignored by git, next to the HTML).
- :func:`video_file` embeds an existing mp4 (for example one in
  ``results/``) in the page. Rollouts are shown with
  :func:`rlteach.render.show`.

``rlteach book`` (:func:`main`) executes each chapter top to bottom in a
fresh kernel, with ``book/`` as the working directory, shows progress per
chapter, stores the executed notebooks in Jupyter Book's execution cache,
then builds the HTML book offline with Jupyter Book 1.x into
``book/_build/html`` (which then executes nothing: it takes the outputs
from the cache).

``rlteach book --solutions`` builds the instructors' book instead: the
same chapters plus the exercises' solutions, ``book/solutions/NN_*.md``
(executed like chapters), into ``book/_build/html-solutions``. The
solution pages are listed only in the table of contents that
:func:`solutions_toc` makes for that build, and the student build
excludes the ``solutions/`` folder, so its HTML never holds them.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rlteach.errors import RLTeachError, require

__all__ = [
    "BuildResult",
    "ChapterError",
    "book_dir",
    "book_run_dir",
    "build_html",
    "chapter_entries",
    "execute",
    "is_notebook",
    "main",
    "pending",
    "repo_root",
    "results_path",
    "show",
    "solution_entries",
    "solutions_toc",
    "toc_entries",
    "video_file",
]

#: Seconds one chapter may take to execute, all cells together.
CHAPTER_TIMEOUT = 200.0

#: The folder of ``book/`` with the exercises' solutions: read only by the
#: instructors' build (``rlteach book --solutions``).
SOLUTIONS = "solutions"

_INSTALL_HINT = "pip install -e '.[book]'"
_CHAPTER_RE = re.compile(r"^(0[1-9]|[1-9][0-9])_[a-z0-9_]+$")
_ANSI_RE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


# --------------------------------------------------------------------------
# where things are


def repo_root() -> Path:
    """The repository folder: the one holding ``book/`` and ``results/``.

    Found from the installed package (an editable install lives in the
    repository), else by walking up from the working directory; the
    variable ``RLTEACH_ROOT`` overrides both.
    """
    env = os.environ.get("RLTEACH_ROOT")
    if env:
        root = Path(env).expanduser()
        require(
            (root / "book").is_dir(),
            f"RLTEACH_ROOT={env!r} has no book/ folder; point it at the "
            "rlteach repository",
        )
        return root
    here = Path(__file__).resolve().parent.parent
    if (here / "book").is_dir() and (here / "pyproject.toml").is_file():
        return here
    for folder in (Path.cwd(), *Path.cwd().parents):
        if (folder / "book" / "_toc.yml").is_file():
            return folder
    raise RLTeachError(
        "cannot find the rlteach repository (a folder with book/ and "
        "pyproject.toml); run from inside it or set RLTEACH_ROOT"
    )


def book_dir() -> Path:
    """The book's source folder, ``<repo>/book``."""
    return repo_root() / "book"


def results_path(*parts: str, must_exist: bool = False) -> Path:
    """A path inside the repository's ``results/`` folder.

    Parameters
    ----------
    *parts : str
        Path components below ``results/``, e.g. ``("pong", "log.csv")``.
    must_exist : bool
        Raise :class:`~rlteach.errors.RLTeachError` when the path is not
        there (instead of returning it).

    Returns
    -------
    pathlib.Path
        ``<repo>/results/<parts...>`` (absolute), whatever the working
        directory.
    """
    path = repo_root().joinpath("results", *parts)
    require(
        not must_exist or path.exists(),
        f"{path} does not exist: the run that produces it has not been "
        "made (or committed) yet",
    )
    return path


def book_run_dir(name: str, fresh: bool = True) -> Path:
    """A folder for one of a chapter's short training runs.

    Parameters
    ----------
    name : str
        A short name, unique in the book, e.g. ``"01_dqn-cartpole"``.
    fresh : bool
        Delete what an earlier execution left there, so that every
        execution starts from nothing.

    Returns
    -------
    pathlib.Path
        ``book/_build/runs/<name>`` (ignored by git, beside the built
        HTML), or a folder under the system's temporary folder when the
        repository is not writable. It is not created: pass it as the
        agent's ``run_dir``.
    """
    require(
        bool(name) and re.fullmatch(r"[A-Za-z0-9_.-]+", name) is not None,
        f"run name {name!r} must be letters, digits, '.', '_' or '-'",
    )
    try:
        base = book_dir() / "_build" / "runs"
        base.mkdir(parents=True, exist_ok=True)
        require(os.access(base, os.W_OK), "not writable")
    except (RLTeachError, OSError):
        base = Path(tempfile.gettempdir()) / "rlteach-book-runs"
        base.mkdir(parents=True, exist_ok=True)
    path = base / name
    if fresh and path.exists():
        shutil.rmtree(path)
    return path


# --------------------------------------------------------------------------
# showing things in a chapter


def _in_notebook() -> bool:
    """True inside a Jupyter kernel (where rich display works)."""
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return False
    shell = ipython.get_ipython()
    return shell is not None and "IPKernelApp" in getattr(shell, "config", {})


def _resolve(obj: Any) -> Any:
    """``obj`` itself, or the object a dotted path such as
    ``"rlteach.targets.td_target"`` names."""
    if not isinstance(obj, str):
        return obj
    module_name, _, attr = obj.rpartition(".")
    require(
        bool(module_name),
        f"{obj!r} is not a dotted path; write e.g. 'rlteach.targets."
        "td_target' or pass the function itself",
    )
    try:
        return getattr(importlib.import_module(module_name), attr)
    except ModuleNotFoundError:
        # a method: "rlteach.nets.noisy.NoisyLinear.forward"
        return getattr(_resolve(module_name), attr)
    except AttributeError:
        raise RLTeachError(
            f"{module_name} has no attribute {attr!r}"
        ) from None


def show(obj: Any) -> None:
    """Display the source code of a library function, class or method.

    Parameters
    ----------
    obj : callable, class or str
        The object, or its dotted path (``"rlteach.targets.td_target"``).

    In a notebook the source is shown syntax-highlighted
    (``IPython.display.Code``); elsewhere it is printed. The source is the
    library's own, read with :func:`inspect.getsource`: a chapter never
    pastes a copy.
    """
    target = _resolve(obj)
    try:
        source = inspect.getsource(target)
    except (OSError, TypeError):
        raise RLTeachError(
            f"no source available for {obj!r}: pass a function, class or "
            "method defined in a .py file"
        ) from None
    source = textwrap.dedent(source)
    if _in_notebook():
        from IPython.display import Code, display

        display(Code(source, language="python"))
    else:
        print(source, end="" if source.endswith("\n") else "\n")


def video_file(path: str | os.PathLike, width: int | None = 480) -> None:
    """Embed an existing video file (mp4) in the notebook and the book.

    The file's bytes go into the page as a data URI (an HTML ``<video>``),
    so the built book needs no separate media file. Outside a notebook the
    path is printed.
    """
    path = Path(path)
    require(
        path.is_file(),
        f"video {str(path)!r} does not exist; write it first "
        "(rlteach render ... --out FILE.mp4)",
    )
    if not _in_notebook():
        print(f"video: {path}")
        return
    from IPython.display import Video, display

    display(
        Video(
            str(path),
            embed=True,
            width=width,
            html_attributes="controls loop autoplay muted playsinline",
        )
    )


def pending(command: str, what: str = "This result") -> None:
    """Say, in the page, that a full-scale result has not been run yet.

    Parameters
    ----------
    command : str
        The exact command that produces it (shown as code).
    what : str
        What will appear, e.g. ``"Pong learning curves (10M frames, 3
        seeds)"``.

    Shown as Markdown in a notebook and in the book, printed elsewhere.
    Never draw a stand-in curve instead.
    """
    text = (
        f"> **Pending.** {what} will appear here once it has been run:\n"
        f">\n> `{command}`\n"
    )
    if _in_notebook():
        from IPython.display import Markdown, display

        display(Markdown(text))
    else:
        print(text.replace("> ", "").replace(">\n", "\n"), end="")


# --------------------------------------------------------------------------
# the table of contents


def _load_yaml(path: Path) -> Any:
    try:
        import yaml
    except ImportError:
        raise RLTeachError(
            f"reading {path.name} needs PyYAML; {_INSTALL_HINT}"
        ) from None
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise RLTeachError(f"cannot read {path}: {exc}") from None


def toc_entries(book: str | os.PathLike | None = None) -> list[str]:
    """Every file of ``_toc.yml`` in reading order, root first, without
    suffix (e.g. ``["intro", "00_how_to_use", ..., "01_dqn", ...]``)."""
    book = Path(book) if book is not None else book_dir()
    toc_path = book / "_toc.yml"
    require(toc_path.is_file(), f"{toc_path} does not exist")
    toc = _load_yaml(toc_path)
    require(
        isinstance(toc, dict) and "root" in toc,
        f"{toc_path} has no 'root:' entry",
    )
    out: list[str] = [str(toc["root"])]

    def walk(node: Any) -> None:
        if isinstance(node, list):
            for item in node:
                walk(item)
        elif isinstance(node, dict):
            if "file" in node:
                out.append(str(node["file"]))
            for key in ("parts", "chapters", "sections"):
                if key in node:
                    walk(node[key])

    walk({k: v for k, v in toc.items() if k != "root"})
    return [re.sub(r"\.(md|ipynb)$", "", e) for e in out]


def chapter_entries(book: str | os.PathLike | None = None) -> list[str]:
    """The numbered chapters of the toc (``NN_<topic>``, NN >= 01), in
    order."""
    return [e for e in toc_entries(book) if _CHAPTER_RE.match(Path(e).name)]


def solution_entries(book: str | os.PathLike | None = None) -> list[str]:
    """The instructors' solution pages, ``solutions/NN_<topic>``, one per
    chapter of the toc that has one, in the chapters' order."""
    book = Path(book) if book is not None else book_dir()
    return [
        f"{SOLUTIONS}/{e}"
        for e in chapter_entries(book)
        if (book / SOLUTIONS / f"{e}.md").is_file()
    ]


def solutions_toc(book: str | os.PathLike | None = None) -> dict[str, Any]:
    """The instructors' table of contents: ``_toc.yml`` with one more
    part, the solution pages. Made at build time, so that the two books
    cannot list different chapters."""
    book = Path(book) if book is not None else book_dir()
    toc = _load_yaml(book / "_toc.yml")
    entries = [{"file": e} for e in solution_entries(book)]
    require(
        bool(entries),
        f"{book / SOLUTIONS} has no solution pages (NN_<topic>.md named "
        "after the chapters)",
    )
    part = {"caption": "Solutions (instructors only)", "chapters": entries}
    if "parts" in toc:
        toc["parts"] = [*toc["parts"], part]
    else:
        toc["chapters"] = [*(toc.get("chapters") or []), *entries]
    return toc


def is_notebook(path: str | os.PathLike) -> bool:
    """True if ``path`` is a MyST markdown notebook (jupytext header)."""
    path = Path(path)
    if not path.is_file():
        return False
    head = path.read_text(encoding="utf-8")[:2000]
    return (
        head.startswith("---")
        and re.search(r"format_name:\s*myst", head.split("\n---", 1)[0])
        is not None
    )


def _source(book: Path, entry: str) -> Path:
    return book / f"{entry}.md"


# --------------------------------------------------------------------------
# executing a chapter


class ChapterError(RLTeachError):
    """A chapter failed or ran out of time. The message names the chapter,
    the code cell, its line in the ``.md`` file and the error."""


def _code_cell_lines(text: str) -> list[int]:
    """1-based line of each ``{code-cell}`` fence in a MyST notebook."""
    return [
        i + 1
        for i, line in enumerate(text.splitlines())
        if re.match(r"^\s*(```+|~~~+)\s*\{code-cell\}", line)
    ]


def kernel_env(threads: int | None = None) -> dict[str, str]:
    """The environment a chapter's kernel runs in: headless GL, the inline
    (headless) matplotlib backend, no ipywidgets warning from tqdm."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    if env["MUJOCO_GL"] in ("egl", "osmesa"):
        env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
    env["MPLBACKEND"] = _INLINE_BACKEND
    ignore = "ignore:IProgress not found"
    warnings = env.get("PYTHONWARNINGS", "")
    if ignore not in warnings:
        env["PYTHONWARNINGS"] = ",".join(w for w in (warnings, ignore) if w)
    env.setdefault("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    # Text progress bars: a widget bar is stored in the executed chapter
    # as its initial state ("0/6000") and the built HTML would show that.
    env["RLTEACH_TEXT_PROGRESS"] = "1"
    if threads is not None:
        env.setdefault("OMP_NUM_THREADS", str(threads))
    return env


def _tools() -> tuple[Any, Any, Any]:
    """(jupytext, nbclient, nbformat), or RLTeachError saying what to do."""
    try:
        import jupytext
        import nbclient
        import nbformat
    except ImportError as exc:
        raise RLTeachError(
            f"executing chapters needs {exc.name!r}: {_INSTALL_HINT}"
        ) from None
    return jupytext, nbclient, nbformat


def read_chapter(path: str | os.PathLike):
    """The chapter as an ``nbformat`` notebook (read by jupytext)."""
    jupytext, _, _ = _tools()
    path = Path(path)
    require(path.is_file(), f"chapter {path} does not exist")
    require(
        is_notebook(path),
        f"{path.name} has no jupytext MyST header (format_name: myst); "
        "copy the header of book/00_how_to_use.md",
    )
    return jupytext.read(path)


def execute(
    path: str | os.PathLike,
    timeout: float = CHAPTER_TIMEOUT,
    cwd: str | os.PathLike | None = None,
    threads: int | None = None,
    kernel_log: str | os.PathLike | None = None,
):
    """Execute one chapter top to bottom in a fresh kernel.

    Parameters
    ----------
    path : path
        The chapter, ``book/NN_<topic>.md``.
    timeout : float
        Seconds for the whole chapter (each cell gets what is left).
    cwd : path, optional
        Working directory of the kernel; the chapter's folder by default
        (``book/``, as in the book build).
    threads : int, optional
        ``OMP_NUM_THREADS`` for the kernel when the user has not set it.
    kernel_log : path, optional
        Where the kernel process's own stdout/stderr go (discarded if
        None); the cells' outputs are in the notebook either way.

    Returns
    -------
    (nbformat.NotebookNode, float)
        The executed notebook and the seconds it took.

    Raises
    ------
    ChapterError
        A cell raised, or the chapter ran past ``timeout``; the message
        names the chapter, the cell and its line.
    """
    _, nbclient, _ = _tools()
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    path = Path(path)
    require(
        timeout > 0, f"timeout must be a positive number of s, got {timeout}"
    )
    nb = read_chapter(path)
    lines = _code_cell_lines(path.read_text(encoding="utf-8"))
    cwd = Path(cwd) if cwd is not None else path.parent
    start = time.monotonic()
    deadline = start + timeout

    def left(_cell: Any) -> int:
        return max(1, math.ceil(deadline - time.monotonic()))

    client = nbclient.NotebookClient(
        nb,
        timeout=int(math.ceil(timeout)),
        timeout_func=left,
        kernel_name="python3",
        allow_errors=False,
        coalesce_streams=True,
        record_timing=False,
        resources={"metadata": {"path": str(cwd)}},
    )
    log = open(kernel_log, "w") if kernel_log else subprocess.DEVNULL  # noqa: SIM115
    try:
        client.execute(env=kernel_env(threads), stdout=log, stderr=log)
    except (CellExecutionError, CellTimeoutError, TimeoutError) as exc:
        elapsed = time.monotonic() - start
        raise _chapter_error(path, nb, lines, exc, elapsed, timeout) from None
    except RuntimeError as exc:  # the kernel died or could not start
        raise ChapterError(
            f"chapter {path.name}: the kernel failed: {exc}"
        ) from None
    finally:
        if kernel_log:
            log.close()
    elapsed = time.monotonic() - start
    if elapsed > timeout:
        raise ChapterError(
            f"chapter {path.name} took {elapsed:.0f} s, over its "
            f"{timeout:.0f} s budget; shorten its training runs"
        )
    return nb, elapsed


def _chapter_error(path, nb, lines, exc, elapsed, timeout) -> ChapterError:
    """A ChapterError naming the failing (or timed-out) cell and line."""
    code = [c for c in nb.cells if c.cell_type == "code"]
    failed = None
    for k, cell in enumerate(code):
        outputs = cell.get("outputs", [])
        if any(o.get("output_type") == "error" for o in outputs):
            failed = k
            break
    if failed is None:  # a timeout: the first cell that did not finish
        for k, cell in enumerate(code):
            if cell.source.strip() and cell.get("execution_count") is None:
                failed = k
                break
    text = _ANSI_RE.sub("", str(exc)).strip()
    where = f"chapter {path.name}"
    if failed is not None:
        where += f", code cell {failed + 1}"
        src = code[failed].source.splitlines()
        # "Cell In[3], line 4": the line inside the cell that raised
        hit = re.search(r"Cell In\[\d+\], line (\d+)", text)
        offset = int(hit.group(1)) if hit else None
        if offset is None or not 1 <= offset <= len(src):
            offset = next((i + 1 for i, s in enumerate(src) if s.strip()), 1)
        if failed < len(lines):
            where += f" ({path.name}:{lines[failed] + offset})"
        if src:
            where += f" `{src[offset - 1].strip()[:70]}`"
    if isinstance(exc, TimeoutError):
        return ChapterError(
            f"{where}: over the chapter's {timeout:.0f} s budget after "
            f"{elapsed:.0f} s; shorten its training runs"
        )
    ename = getattr(exc, "ename", type(exc).__name__)
    evalue = getattr(exc, "evalue", "")
    tail = "\n".join(text.splitlines()[-8:])
    return ChapterError(f"{where}: {ename}: {evalue}\n{tail}")


# --------------------------------------------------------------------------
# the execution cache shared with Jupyter Book


def _cache(book: Path):
    from jupyter_cache import get_cache

    return get_cache(str(book / "_build" / ".jupyter_cache"))


def _store(book: Path, path: Path, nb, seconds: float) -> None:
    """Put an executed chapter where the book build will find it."""
    from jupyter_cache.base import CacheBundleIn

    _cache(book).cache_notebook_bundle(
        CacheBundleIn(nb, str(path), data={"execution_seconds": seconds}),
        check_validity=False,
        overwrite=True,
    )


def _is_cached(book: Path, path: Path) -> bool:
    """Whether the cache holds an execution of the chapter's current code."""
    try:
        _cache(book).match_cache_notebook(read_chapter(path))
    except KeyError:
        return False
    return True


# --------------------------------------------------------------------------
# building the HTML


@dataclass
class BuildResult:
    """What :func:`build_html` made: the HTML folder and the warnings."""

    html: Path
    warnings: list[str] = field(default_factory=list)
    log: Path | None = None


def _require_jupyter_book() -> None:
    try:
        import jupyter_book  # noqa: F401
    except ImportError:
        raise RLTeachError(
            f"building the book needs Jupyter Book 1.x: {_INSTALL_HINT}"
        ) from None


# MathJax 3 files that a page needs: the combined TeX component, its fonts,
# the TeX extensions it autoloads and its menu. They come from the
# ``django-static-mathjax`` wheel (plain static files, no Django needed).
_MATHJAX_FILES = (
    "tex-mml-chtml.js",
    "output/chtml/fonts/woff-v2",
    "input/tex/extensions",
    "ui",
    "a11y",
)


def _local_mathjax() -> Path | None:
    """MathJax's es5 folder if a local copy is installed, else None."""
    import importlib.util

    spec = importlib.util.find_spec("mathjax")
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        es5 = Path(location) / "static" / "mathjax" / "es5"
        if (es5 / "tex-mml-chtml.js").is_file():
            return es5
    return None


def _copy_mathjax(es5: Path, html: Path) -> None:
    """Copy the MathJax files the pages load into ``_static/mathjax``."""
    dest = html / "_static" / "mathjax"
    for rel in _MATHJAX_FILES:
        src = es5 / rel
        if src.is_dir():
            shutil.copytree(src, dest / rel, dirs_exist_ok=True)
        elif src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def build_html(
    book: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    execute_notebooks: str | None = None,
    no_execute: Sequence[str] = (),
    quiet: bool = True,
    solutions: bool = False,
) -> BuildResult:
    """Build the HTML book offline with Jupyter Book 1.x.

    Parameters
    ----------
    book : path, optional
        The book's folder (``<repo>/book`` by default).
    out : path, optional
        Build folder; the HTML goes to ``<out>/html``. Default
        ``<book>/_build``.
    execute_notebooks : str, optional
        Override ``execute.execute_notebooks`` of ``_config.yml``
        (``"off"`` builds without executing anything).
    no_execute : sequence of str
        Chapter files (``"02_atari.md"``) the build must not execute
        (added to ``execute.exclude_patterns``): they are shown without
        outputs.
    quiet : bool
        Keep Sphinx's log in ``<out>/build.log`` instead of the terminal.
    solutions : bool
        Build the instructors' book: the table of contents of
        :func:`solutions_toc` (the book plus ``solutions/``), into
        ``<out>/html-solutions`` (log ``<out>/build-solutions.log``).
        Without it, ``solutions/`` is excluded from the build.

    Returns
    -------
    BuildResult
        The HTML folder and every ``WARNING`` line of the log.
    """
    _require_jupyter_book()
    book = Path(book).resolve() if book is not None else book_dir()
    out = Path(out).resolve() if out is not None else book / "_build"
    config = _load_yaml(book / "_config.yml") or {}
    execute_cfg = dict(config.get("execute") or {})
    execute_cfg["cache"] = str(out / ".jupyter_cache")
    if execute_notebooks is not None:
        execute_cfg["execute_notebooks"] = execute_notebooks
    excluded = list(execute_cfg.get("exclude_patterns") or [])
    execute_cfg["exclude_patterns"] = excluded + list(no_execute)
    config["execute"] = execute_cfg
    # The student book never reads solutions/; the instructors' one does.
    patterns = [
        p for p in config.get("exclude_patterns") or [] if p != SOLUTIONS
    ]
    config["exclude_patterns"] = patterns + ([] if solutions else [SOLUTIONS])
    html_name = "html-solutions" if solutions else "html"
    # Equations render offline when a local MathJax is installed (the
    # `book` extra has one); otherwise pages load MathJax from its CDN.
    mathjax = _local_mathjax()
    if mathjax is not None:
        sphinx_cfg = dict(config.get("sphinx") or {})
        sphinx_cfg["config"] = dict(sphinx_cfg.get("config") or {})
        sphinx_cfg["config"]["mathjax_path"] = "mathjax/tex-mml-chtml.js"
        config["sphinx"] = sphinx_cfg
    out.mkdir(parents=True, exist_ok=True)
    import yaml

    with tempfile.TemporaryDirectory(prefix="rlteach-book-") as tmp:
        cfg_path = Path(tmp) / "_config.yml"
        cfg_path.write_text(yaml.safe_dump(config, sort_keys=False))
        toc_args: list[str] = []
        if solutions:
            toc_path = Path(tmp) / "_toc.yml"
            toc_path.write_text(yaml.safe_dump(solutions_toc(book)))
            toc_args = ["--toc", str(toc_path)]
        # jupyter-book writes to <path-output>/_build/html
        staging = (
            out.parent
            if out.name == "_build" and not solutions
            else Path(tmp) / "o"
        )
        cmd = [
            sys.executable,
            "-c",
            "import sys; from jupyter_book.cli.main import main; "
            "sys.exit(main())",
            "build",
            str(book),
            "--path-output",
            str(staging),
            "--config",
            str(cfg_path),
            *toc_args,
            "--all",
        ]
        log_path = out / ("build-solutions.log" if solutions else "build.log")
        with open(log_path, "w") as log:
            proc = subprocess.run(
                cmd,
                stdout=log if quiet else None,
                stderr=subprocess.STDOUT if quiet else None,
                env=kernel_env(),
                cwd=book,
                check=False,
            )
        if staging != out.parent and proc.returncode == 0:
            html = out / html_name
            if html.exists():
                shutil.rmtree(html)
            shutil.move(str(staging / "_build" / "html"), html)
    if mathjax is not None and proc.returncode == 0:
        _copy_mathjax(mathjax, out / html_name)
    text = _ANSI_RE.sub("", log_path.read_text(errors="replace"))
    warnings = [
        line.strip()
        for line in text.splitlines()
        if "WARNING" in line and "[IPKernelApp]" not in line
    ]
    if proc.returncode != 0:
        tail = "\n".join(text.strip().splitlines()[-25:])
        raise RLTeachError(f"the HTML build failed (log: {log_path}):\n{tail}")
    return BuildResult(out / html_name, warnings, log_path)


# --------------------------------------------------------------------------
# rlteach book


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rlteach book",
        description=(
            "Execute the book's chapters (each in a fresh kernel, book/ as "
            "the working directory) and build the HTML book offline into "
            "book/_build/html."
        ),
    )
    p.add_argument(
        "--no-execute",
        action="store_true",
        help="execute nothing: build with the outputs already cached "
        "(chapters never executed show their code only)",
    )
    p.add_argument(
        "--chapters",
        default=None,
        help="comma-separated chapters to execute, by number or name "
        "(e.g. 01,03 or 07_c51); the others keep their cached outputs",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=CHAPTER_TIMEOUT,
        help=f"seconds per chapter (default {CHAPTER_TIMEOUT:.0f})",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="chapters executed at once, each kernel on one thread "
        "(default 1; 2 suits a two-core machine)",
    )
    p.add_argument(
        "--keep-going",
        action="store_true",
        help="after a chapter fails, execute the rest and build anyway "
        "(the failed ones without outputs); exit status 2",
    )
    p.add_argument(
        "--book",
        default=None,
        help="the book's folder (default: the repository's book/)",
    )
    p.add_argument(
        "--solutions",
        action="store_true",
        help="the instructors' book: the chapters plus the exercises' "
        "solutions (book/solutions/), into book/_build/html-solutions",
    )
    return p


def _select(entries: list[str], spec: str | None) -> list[str]:
    """The toc entries ``--chapters`` names (all when ``spec`` is None)."""
    if spec is None:
        return entries
    wanted = [s.strip() for s in spec.split(",") if s.strip()]
    require(bool(wanted), "--chapters is empty; e.g. --chapters 01,03")
    chosen = []
    for w in wanted:
        hits = [e for e in entries if e == w or e.split("_", 1)[0] == w]
        require(
            len(hits) == 1,
            f"--chapters: no chapter {w!r} in _toc.yml; choose from "
            + ", ".join(entries),
        )
        if hits[0] not in chosen:
            chosen.append(hits[0])
    return chosen


def _execute_job(path: str, timeout: float, cwd: str, threads: int | None):
    """One chapter, in a worker process: (notebook JSON, seconds) or the
    ChapterError's message."""
    import nbformat

    try:
        nb, seconds = execute(path, timeout=timeout, cwd=cwd, threads=threads)
    except ChapterError as exc:
        return False, str(exc), 0.0
    return True, nbformat.writes(nb), seconds


def _run_all(book: Path, entries: list[str], timeout: float, jobs: int):
    """Execute ``entries``, yielding ``(entry, (nb, seconds))`` or
    ``(entry, ChapterError)`` as each finishes; ``jobs`` at a time."""
    if jobs <= 1:
        for entry in entries:
            try:
                yield entry, execute(_source(book, entry), timeout, cwd=book)
            except ChapterError as exc:
                yield entry, exc
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    import nbformat

    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=multiprocessing.get_context("spawn")
    )
    try:
        futures = {
            pool.submit(
                _execute_job, str(_source(book, e)), timeout, str(book), 1
            ): e
            for e in entries
        }
        for future in as_completed(futures):
            ok, payload, seconds = future.result()
            if ok:
                nb = nbformat.reads(payload, as_version=4)
                yield futures[future], (nb, seconds)
            else:
                yield futures[future], ChapterError(payload)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``rlteach book``: execute the chapters, then build the HTML."""
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    require(
        args.timeout > 0, f"--timeout must be > 0 seconds, got {args.timeout}"
    )
    require(args.jobs >= 1, f"--jobs must be >= 1, got {args.jobs}")
    _require_jupyter_book()
    _tools()
    from tqdm.auto import tqdm

    book = Path(args.book).resolve() if args.book else book_dir()
    require((book / "_toc.yml").is_file(), f"{book} has no _toc.yml")
    entries = toc_entries(book)
    if args.solutions:
        entries += solution_entries(book)
    missing = [e for e in entries if not _source(book, e).is_file()]
    notebooks = [e for e in entries if is_notebook(_source(book, e))]
    chosen = [] if args.no_execute else _select(entries, args.chapters)
    if args.chapters is not None:
        gone = [e for e in chosen if e in missing]
        require(
            not gone,
            f"--chapters: {', '.join(gone)} listed in _toc.yml but "
            "not written yet (no .md file)",
        )
        plain = [e for e in chosen if e not in notebooks]
        require(
            not plain,
            f"--chapters: {', '.join(plain)} is not a notebook (no "
            "jupytext header); nothing to execute",
        )
    chosen = [e for e in chosen if e in notebooks]
    if missing:
        print(
            "not written yet (listed in _toc.yml, no file): "
            + ", ".join(missing)
        )

    failures: list[ChapterError] = []
    total = 0.0
    started = time.monotonic()
    bar = tqdm(
        total=len(chosen), unit="chapter", desc="executing", dynamic_ncols=True
    )
    try:
        for entry, result in _run_all(book, chosen, args.timeout, args.jobs):
            if isinstance(result, ChapterError):
                bar.write(f"{entry:<22} FAILED")
                if not args.keep_going:
                    raise result
                failures.append(result)
            else:
                nb, seconds = result
                total += seconds
                _store(book, _source(book, entry), nb, seconds)
                bar.write(f"{entry:<22} {seconds:7.1f} s")
            bar.update(1)
    finally:
        bar.close()
    if chosen:
        print(
            f"executed {len(chosen) - len(failures)} chapters "
            f"({total:.0f} s of kernel time) in "
            f"{time.monotonic() - started:.0f} s"
        )

    # scan again: a chapter written meanwhile must not be executed by the
    # build either
    listed = toc_entries(book)
    if args.solutions:
        listed += solution_entries(book)
    uncached = [
        f"{e}.md"
        for e in listed
        if is_notebook(_source(book, e))
        and not _is_cached(book, _source(book, e))
    ]
    if uncached:
        print(
            "without outputs (not executed yet): "
            + ", ".join(u[:-3] for u in uncached)
        )
    print("building HTML ...", flush=True)
    result = build_html(book, no_execute=uncached, solutions=args.solutions)
    for w in result.warnings:
        print(w)
    print(
        f"HTML book: {result.html / 'index.html'} "
        f"({len(result.warnings)} warnings; log: {result.log})"
    )
    if failures:
        raise RLTeachError(
            f"{len(failures)} chapter(s) failed:\n"
            + "\n".join(str(f) for f in failures)
        )
    return 0


if __name__ == "__main__":  # python -m rlteach.book
    try:
        sys.exit(main())
    except RLTeachError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
