"""Benchmark 7: how long the book takes to execute, and the tests to run.

Book: the seconds each chapter took the last time ``rlteach book``
executed it, read from the execution cache the book shares with Jupyter
Book (``book/_build/.jupyter_cache``; ``rlteach book`` stores each
chapter's wall time with its executed notebook). A chapter whose current
source no longer matches its cached run is marked stale; one never
executed is listed as missing. Nothing is executed here.

Tests: ``pytest`` is run here, in a subprocess, on a subset and timed:
the derivation tests (``tests/derivations``, two workers) in the full
size, one derivation file in the quick size, none in the tiny size. The
learning tests and the book build take minutes each and are left out.

Usage: ``python -m benchmarks.bench_book [--quick]``
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import common
from benchmarks.cli import standalone

NAME = "book"
PYTEST = {
    "tiny": None,
    "quick": ["tests/derivations/test_targets.py", "-q"],
    "full": ["tests/derivations", "-q", "-n", "2"],
}


def chapter_times(book: Path) -> list[dict]:
    """Latest cached execution of each chapter: seconds, and whether the
    chapter's code changed since."""
    from rlteach import book as rbook

    entries = rbook.chapter_entries(book)
    records: dict[str, object] = {}
    cache = None
    if (book / "_build" / ".jupyter_cache").is_dir():
        from jupyter_cache import get_cache

        cache = get_cache(str(book / "_build" / ".jupyter_cache"))
        for rec in cache.list_cache_records():
            old = records.get(rec.uri)
            if old is None or rec.created > old.created:
                records[rec.uri] = rec
    rows = []
    for entry in entries:
        path = (book / entry).with_suffix(".md")
        rec = records.get(str(path.resolve())) or records.get(str(path))
        current = False
        if rec is not None and cache is not None:
            try:
                match = cache.match_cache_notebook(rbook.read_chapter(path))
                current = match.pk == rec.pk
            except KeyError:
                current = False
        rows.append(
            {
                "chapter": entry,
                "seconds": None
                if rec is None
                else rec.data.get("execution_seconds"),
                "executed": None if rec is None else str(rec.created),
                "current": current,
            }
        )
    return rows


def pytest_time(args: list[str] | None) -> dict:
    if args is None:
        return {"args": None, "seconds": None, "summary": "not run (tiny)"}
    cmd = [sys.executable, "-m", "pytest", *args, "-p", "no:cacheprovider"]
    t = time.perf_counter()
    proc = subprocess.run(
        cmd, cwd=common.REPO, capture_output=True, text=True, check=False
    )
    seconds = time.perf_counter() - t
    lines = [x for x in proc.stdout.splitlines() if x.strip()]
    summary = next(
        (x.strip("= ") for x in reversed(lines) if re.search(r" in ", x)),
        lines[-1] if lines else "",
    )
    return {
        "args": args,
        "seconds": seconds,
        "summary": summary,
        "returncode": proc.returncode,
    }


def run(size: str = "full", repeats: int | None = None, threads: int = 1):
    load0, t0 = common.load_average(), time.perf_counter()
    book = common.REPO / "book"
    chapters = chapter_times(book)
    done = [c for c in chapters if c["seconds"] is not None]
    total = sum(c["seconds"] for c in done)
    tests = pytest_time(PYTEST[size])
    common.print_table(
        "Book: seconds per chapter at its last execution by `rlteach book` "
        "(from the execution cache)",
        ["chapter", "seconds", "code unchanged since"],
        [
            [
                c["chapter"],
                c["seconds"] if c["seconds"] is not None else "never run",
                "yes" if c["current"] else "no",
            ]
            for c in chapters
        ]
        + [["all cached chapters", total, ""]],
    )
    if tests["seconds"] is not None:
        print(
            f"pytest {' '.join(tests['args'])}: {tests['seconds']:.1f} s "
            f"wall ({tests['summary']})"
        )
    return common.result(
        NAME,
        settings={"size": size, "pytest_args": tests["args"]},
        rows=chapters,
        notes=[
            "chapter times are wall seconds recorded by `rlteach book` "
            "when it executed each chapter (it may run several chapters "
            "at once, one torch thread each); nothing is executed here",
        ],
        load_before=load0,
        seconds=time.perf_counter() - t0,
    ) | {
        "book_seconds_total": total,
        "chapters_cached": len(done),
        "chapters_total": len(chapters),
        "chapters_current": sum(c["current"] for c in chapters),
        "pytest": tests,
    }


if __name__ == "__main__":
    standalone(run)
