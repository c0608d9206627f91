"""The command line a benchmark module gets when it runs on its own."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from benchmarks import common


def standalone(run: Callable, argv: list[str] | None = None) -> None:
    """``python -m benchmarks.bench_x [--quick] [--repeats N] [--out D]``."""
    p = argparse.ArgumentParser(description=sys.modules["__main__"].__doc__)
    p.add_argument("--quick", action="store_true", help="small sizes")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=common.RESULTS)
    args = p.parse_args(argv)
    record = run(
        "quick" if args.quick else "full",
        repeats=args.repeats,
        threads=args.threads,
    )
    print(f"wrote {common.write_json(record, args.out)}")
