"""A progress bar that works in terminals and notebooks (tqdm.auto)."""

from __future__ import annotations

import math
import os

from tqdm.auto import tqdm as auto_tqdm
from tqdm.std import tqdm as text_tqdm


def progress_bar(total: int, initial: int = 0, desc: str = "", **kw):
    """A tqdm bar over env steps; quiet when ``RLTEACH_QUIET=1``.

    In a notebook the bar is a widget, except with
    ``RLTEACH_TEXT_PROGRESS=1`` (set when the book executes chapters: a
    saved widget shows only its initial state, text shows the last).
    """
    disable = kw.pop("disable", os.environ.get("RLTEACH_QUIET") == "1")
    text = os.environ.get("RLTEACH_TEXT_PROGRESS") == "1"
    tqdm = text_tqdm if text else auto_tqdm
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="step",
        dynamic_ncols=True,
        mininterval=0.5,
        disable=disable,
        **kw,
    )


def postfix(recent_return: float, steps_per_second: float) -> dict:
    """The bar's postfix: recent return and steps/s."""
    ret = "n/a" if math.isnan(recent_return) else f"{recent_return:.1f}"
    return {"return": ret, "steps/s": f"{steps_per_second:.0f}"}
