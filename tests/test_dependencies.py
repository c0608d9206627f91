"""Every third-party import is declared in the extra that its part needs.

A package installed by hand on one machine must not be what makes the
book or the tests work there: a fresh machine installs only what
``pyproject.toml`` declares. So this test reads the imports of every
``.py`` file of ``rlteach/``, ``tests/`` and ``benchmarks/`` and of every
code cell of the book's chapters and assignments, maps each top-level
module to the distribution that provides it
(``importlib.metadata.packages_distributions``) and checks that the
distribution is a *direct* requirement of the install that runs that
part:

- the book's chapters: the core dependencies and the ``book`` extra
  (``pip install -e ".[book]" && rlteach book``);
- the assignments: core and ``assign``;
- the tests: core and ``dev`` (``pip install -e ".[dev]" && pytest``);
- the benchmarks: core and ``bench``;
- the library: core for module-level imports; an import inside a
  function (an optional feature, such as ``rlteach book``) must be in
  some extra (the same for the benchmarks' lazy imports).

A module that no installed distribution provides fails too: on a fresh
machine it would not be there.
"""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
LOCAL = {"rlteach", "tests", "benchmarks", "conftest", "__future__"}
CELL = re.compile(r"^```\{code-cell\}[^\n]*\n(.*?)^```", re.M | re.S)


def _name(requirement: str) -> str:
    """``"gymnasium[atari]==1.4.0"`` -> ``"gymnasium"`` (PEP 503 form)."""
    name = re.match(r"[A-Za-z0-9_.\-]+", requirement.strip()).group(0)
    return re.sub(r"[-_.]+", "-", name).lower()


def _extras(requirement: str) -> list[str]:
    found = re.match(r"[A-Za-z0-9_.\-]+\[([^\]]*)\]", requirement.strip())
    return [e.strip() for e in found.group(1).split(",")] if found else []


def declared(extra: str | None) -> set[str]:
    """Direct requirements of the core install plus ``extra``.

    An extra may include others through the project's own name
    (``"rlteach[book,assign]"``); those are followed.
    """
    project = PYPROJECT["project"]
    names = {_name(r) for r in project["dependencies"]}
    todo, seen = [extra] if extra else [], set()
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        seen.add(current)
        for req in project["optional-dependencies"][current]:
            if _name(req) == _name(project["name"]):
                todo.extend(_extras(req))
            else:
                names.add(_name(req))
    return names


def all_extras() -> set[str]:
    names = declared(None)
    for extra in PYPROJECT["project"]["optional-dependencies"]:
        names |= declared(extra)
    return names


def imports(source: str) -> list[tuple[str, bool]]:
    """Top-level modules imported by ``source``: (name, at module level)."""
    tree = ast.parse(source)
    top_level = {id(node) for node in tree.body}
    # an import guarded by `if TYPE_CHECKING` / `try` at module level is
    # still a module-level import: look one level into those blocks
    for node in tree.body:
        if isinstance(node, ast.If | ast.Try):
            top_level |= {id(n) for n in ast.walk(node)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names = [node.module]
        else:
            continue
        for name in names:
            found.append((name.split(".")[0], id(node) in top_level))
    return found


def cell_source(markdown: str) -> str:
    """The code cells of a MyST notebook: cell options (``:tags: ...`` or
    a ``---`` YAML block at the top of a cell), magics and shell lines
    dropped."""
    cells = []
    for body in CELL.findall(markdown):
        lines = body.splitlines()
        if lines and lines[0].strip() == "---":
            end = lines.index("---", 1) if "---" in lines[1:] else 0
            lines = lines[end + 1 :]
        while lines and re.match(r"^:[\w-]+:", lines[0]):
            lines = lines[1:]
        cells.append(
            "\n".join(
                line
                for line in lines
                if not line.lstrip().startswith(("%", "!"))
            )
        )
    return "\n\n".join(cells)


def third_party(name: str) -> bool:
    return name not in LOCAL and name not in sys.stdlib_module_names


PROVIDERS = md.packages_distributions()


def distributions(module: str) -> set[str]:
    return {_name(d) for d in PROVIDERS.get(module, [])}


def parts() -> list[tuple[str, Path, str, set[str]]]:
    """(label, file, source, allowed distributions) of every part."""
    core = declared(None)
    found = []
    for path in sorted((ROOT / "rlteach").rglob("*.py")):
        found.append(("library", path, path.read_text(), core))
    for path in sorted((ROOT / "tests").rglob("*.py")):
        found.append(("tests", path, path.read_text(), declared("dev")))
    for path in sorted((ROOT / "benchmarks").rglob("*.py")):
        found.append(("benchmarks", path, path.read_text(), declared("bench")))
    for path in sorted((ROOT / "book").glob("*.md")):
        source = cell_source(path.read_text())
        found.append(("book", path, source, declared("book")))
    for path in sorted((ROOT / "book" / "assignments").glob("*.md")):
        source = cell_source(path.read_text())
        found.append(("assignments", path, source, declared("assign")))
    return found


def undeclared() -> list[str]:
    any_extra = all_extras()
    problems = []
    for label, path, source, allowed in parts():
        rel = path.relative_to(ROOT)
        for module, at_top in imports(source):
            if not third_party(module):
                continue
            dists = distributions(module)
            if not dists:
                problems.append(
                    f"{rel}: imports {module!r}, which no installed "
                    "distribution provides"
                )
                continue
            # lazy imports of the library and the benchmarks serve
            # optional features (`rlteach book`, a built book's cache):
            # any extra will do; everything else needs its part's install
            ok = allowed
            if label in ("library", "benchmarks") and not at_top:
                ok = any_extra
            if not dists & ok:
                problems.append(
                    f"{rel}: imports {module!r} (from {sorted(dists)}), "
                    f"not a direct requirement of the {label} install"
                )
    return sorted(set(problems))


def test_every_third_party_import_is_declared():
    problems = undeclared()
    assert not problems, "\n".join(problems)


def test_the_scan_sees_imports_in_functions_and_cells():
    """The parser finds nested imports and chapter cells (else the check
    above could pass by seeing nothing)."""
    found = imports("import os\ndef f():\n    from scipy import stats\n")
    assert found == [("os", True), ("scipy", False)]
    cells = cell_source(
        "text\n```{code-cell} ipython3\n%matplotlib inline\n"
        "import numpy as np\n```\nmore\n```python\nimport nope\n```\n"
        "```{code-cell} ipython3\n:tags: [remove-input]\n\nimport os\n```\n"
        "```{code-cell} ipython3\n---\ntags: [x]\n---\nimport re\n```\n"
    )
    assert [m for m, _ in imports(cells)] == ["numpy", "os", "re"]
    chapter_modules = {
        m for _, p, s, _ in parts() if p.suffix == ".md" for m, _ in imports(s)
    }
    assert {"torch", "numpy", "rlteach"} <= chapter_modules


@pytest.mark.parametrize(
    "extra, inside, outside",
    [
        ("dev", {"pytest", "otter-grader", "stable-baselines3"}, set()),
        ("book", {"jupyter-book", "scipy"}, {"pytest"}),
        (None, {"torch", "numpy"}, {"scipy", "pytest"}),
    ],
)
def test_declared_follows_self_referencing_extras(extra, inside, outside):
    names = declared(extra)
    assert inside <= names
    assert not outside & names
