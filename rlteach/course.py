r"""What a course taught from the book needs, kept in one place.

- :data:`PREREQUISITES`: which chapters each chapter builds on. The course
  page (``book/course.md``) draws it with :func:`draw_prerequisites`, and
  the tests check it against the chapters.
- The boxes of a chapter, read from its source: the learning objectives
  at the top, the tagged exercises, and in each algorithm chapter the
  "Key equations" and algorithm boxes at the end.
  :func:`labelled_equations`, :func:`key_equations_listed` and
  :func:`library_names` let a test prove that these boxes list exactly
  the chapter's labelled equations and name functions that exist, so the
  boxes cannot drift from the derivation or the code.
- :func:`functions_citing`: the library functions whose docstring says
  ``Book: <label>`` (read from the source, nothing imported).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

__all__ = [
    "ALGORITHM_CHAPTERS",
    "PREREQUISITES",
    "TITLES",
    "admonitions",
    "draw_prerequisites",
    "exercises",
    "functions_citing",
    "key_equations_listed",
    "labelled_equations",
    "library_names",
    "EXERCISE_TAG",
]

#: Short titles of the chapters, by number.
TITLES: dict[int, str] = {
    1: "DQN",
    2: "Atari",
    3: "Double DQN",
    4: "Dueling",
    5: "Prioritized replay",
    6: "Noisy nets",
    7: "C51",
    8: "n-step",
    9: "Rainbow",
    10: "Soft policy iteration",
    11: "SAC",
    12: "Learned temperature",
    13: "DDPG and TD3",
    14: "Open questions",
}

#: The chapters each chapter needs read first (direct prerequisites only).
PREREQUISITES: dict[int, tuple[int, ...]] = {
    1: (),
    2: (1,),
    3: (1,),
    4: (1,),
    5: (1,),
    6: (1,),
    7: (1,),
    8: (1,),
    9: (3, 4, 5, 6, 7, 8),
    10: (1,),
    11: (3, 10),
    12: (11,),
    13: (3, 11),
    14: (2, 6, 8, 11, 12),
}

#: The chapters that end with "Key equations" and an algorithm box.
ALGORITHM_CHAPTERS: tuple[str, ...] = (
    "01_dqn",
    "03_double",
    "04_dueling",
    "05_per",
    "06_noisy",
    "07_c51",
    "08_nstep",
    "09_rainbow",
    "11_sac",
    "12_temperature",
    "13_ddpg_td3",
)

#: The tag that starts every exercise: difficulty 1-3 and minutes, and
#: for the multi-seed ones the compute they need, e.g.
#: ``*(difficulty 2, 40 min; runs: 10 x 1 min CPU)*``.
EXERCISE_TAG = re.compile(
    r"^\*\(difficulty (?P<difficulty>[123]), (?P<minutes>\d+) min"
    r"(?:; runs: (?P<runs>[^)]+))?\)\*"
)

_LABEL = re.compile(r"\$\$\s*\((eq-[a-z0-9-]+)\)\s*$", re.M)
_FENCE = re.compile(
    r"^(?P<fence>`{3,}|:{3,})\{admonition\}\s*(?P<title>.*?)\s*\n"
    r"(?P<body>.*?)^(?P=fence)\s*$",
    re.M | re.S,
)


def labelled_equations(text: str) -> list[str]:
    """The labels of the displayed equations of a chapter, in order
    (``$$ ... $$ (eq-label)``)."""
    return _LABEL.findall(text)


def admonitions(text: str) -> list[tuple[str, str]]:
    """Every ``{admonition}`` of a chapter as ``(title, body)``."""
    return [(m["title"], m["body"]) for m in _FENCE.finditer(text)]


def _box(text: str, title_start: str) -> str | None:
    hits = [b for t, b in admonitions(text) if t.startswith(title_start)]
    return hits[0] if len(hits) == 1 else None


def key_equations_listed(text: str) -> list[str] | None:
    """The labels the chapter's "Key equations" box lists, in order, or
    None when the chapter has no such box (or more than one)."""
    body = _box(text, "Key equations")
    if body is None:
        return None
    return re.findall(r"\{eq\}`(eq-[a-z0-9-]+)`", body)


def library_names(body: str) -> list[str]:
    """The dotted library names a box shows as code, e.g.
    ``rlteach.targets.td_target``."""
    return re.findall(r"`(rlteach(?:\.[A-Za-z_][A-Za-z0-9_]*)+)`", body)


def exercises(text: str) -> list[str]:
    """The items of the chapter's ``## Exercises`` list (each the text
    after ``N. ``, continuation lines included)."""
    part = text.split("\n## Exercises", 1)
    if len(part) < 2:
        return []
    section = re.split(r"\n#{1,2} ", part[1][1:], maxsplit=1)[0]
    section = section.split("\n```", 1)[0]
    items = re.split(r"^\d+\. ", section, flags=re.M)[1:]
    return [" ".join(i.split()) for i in items]


def functions_citing(root: str | Path | None = None) -> dict[str, list[str]]:
    """``{label: [dotted names]}`` of the library's functions, classes
    and methods whose docstring says ``Book: <label>``.

    Read from the sources with :mod:`ast`, so no module is imported.
    """
    root = Path(root) if root is not None else Path(__file__).parent
    out: dict[str, list[str]] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).with_suffix("")
        module = ".".join(p for p in rel.parts if p != "__init__")
        tree = ast.parse(path.read_text(encoding="utf-8"))

        def visit(node: Any, prefix: str) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(
                    child,
                    ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef,
                ):
                    name = f"{prefix}.{child.name}"
                    doc = ast.get_docstring(child) or ""
                    for label in re.findall(r"Book: (eq-[a-z0-9-]+)", doc):
                        out.setdefault(label, []).append(name)
                    if isinstance(child, ast.ClassDef):
                        visit(child, name)

        visit(tree, module)
    return out


def _depths(prereq: dict[int, tuple[int, ...]]) -> dict[int, int]:
    """Longest path from a chapter without prerequisites."""
    depth: dict[int, int] = {}

    def d(n: int) -> int:
        if n not in depth:
            depth[n] = 1 + max((d(p) for p in prereq[n]), default=-1)
        return depth[n]

    for n in prereq:
        d(n)
    return depth


def draw_prerequisites(
    prereq: dict[int, tuple[int, ...]] | None = None,
    titles: dict[int, str] | None = None,
    ax: Any = None,
):
    """Draw the prerequisite graph with matplotlib: one column per depth
    (the longest chain of prerequisites), an arrow from each chapter to
    those that build on it. Returns the figure."""
    import matplotlib.pyplot as plt

    prereq = PREREQUISITES if prereq is None else prereq
    titles = TITLES if titles is None else titles
    depth = _depths(prereq)
    columns: dict[int, list[int]] = {}
    for n in sorted(prereq):
        columns.setdefault(depth[n], []).append(n)
    part_two = {10, 11, 12, 13}
    # value-based chapters above, actor-critic below, the rest between
    band = {
        n: 0.0 if n <= 9 else -5.5 if n in part_two else -2.7 for n in prereq
    }
    pos = {}
    for col, nodes in columns.items():
        for centre in sorted(set(band[n] for n in nodes)):
            here = [n for n in nodes if band[n] == centre]
            for row, n in enumerate(here):
                y = centre - (row - (len(here) - 1) / 2) * 0.9
                pos[n] = (col * 3.0, y)
    if ax is None:
        _, ax = plt.subplots(figsize=(11, 6.5))
    for n, ps in prereq.items():
        for p in ps:
            ax.annotate(
                "",
                xy=pos[n],
                xytext=pos[p],
                arrowprops=dict(
                    arrowstyle="-|>",
                    color="0.45",
                    lw=1.0,
                    shrinkA=24,
                    shrinkB=24,
                    connectionstyle="arc3,rad=0.06",
                ),
            )
    for n, (x, y) in pos.items():
        colour = "#fde0c5" if n in part_two else "#d5e5f5"
        if n == 14:
            colour = "#e4e4e4"
        ax.text(
            x,
            y,
            f"{n}. {titles.get(n, '')}",
            ha="center",
            va="center",
            fontsize=9,
            bbox=dict(boxstyle="round,pad=0.4", fc=colour, ec="0.3"),
        )
    xs = [x for x, _ in pos.values()]
    ys = [y for _, y in pos.values()]
    ax.set_xlim(min(xs) - 1.6, max(xs) + 1.6)
    ax.set_ylim(min(ys) - 0.8, max(ys) + 0.8)
    ax.axis("off")
    return ax.figure
