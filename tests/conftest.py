"""Test-wide settings: headless, one torch thread per pytest worker."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RLTEACH_QUIET", "1")

import torch  # noqa: E402

# pytest -n 2 runs two workers on two cores: more threads only contend.
torch.set_num_threads(1)


# --------------------------------------------------------------------------
# the HTML book, built once per test run (not once per pytest-xdist worker)

import contextlib  # noqa: E402
import fcntl  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def book_html(tmp_path_factory):
    """``book.build_html`` of the whole book, without executing: the
    BuildResult. Workers share one build through a lock in the run's
    common temporary folder; the first builds, the others read it."""
    from rlteach import book

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of this run
    out = root / "book-html" / "_build"
    done = root / "book-html" / "result.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(root / "book-html.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.is_file():
                result = book.build_html(
                    Path(__file__).resolve().parents[1] / "book",
                    out=out,
                    execute_notebooks="off",
                )
                done.write_text(
                    json.dumps(
                        {
                            "html": str(result.html),
                            "warnings": result.warnings,
                            "log": str(result.log) if result.log else None,
                        }
                    )
                )
        finally:
            with contextlib.suppress(OSError):
                fcntl.flock(lock, fcntl.LOCK_UN)
    data = json.loads(done.read_text())
    return book.BuildResult(
        Path(data["html"]),
        data["warnings"],
        Path(data["log"]) if data["log"] else None,
    )
