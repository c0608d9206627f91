"""One label ties an equation of the book, its function and its tests.

A chapter labels an equation ``$$ ... $$ (eq-td-target)``; the docstring of
the function that implements it says ``Book: eq-td-target``; its tests are
named ``test_eq_td_target_*``; and the chapter shows that function's source
next to the equation (``{literalinclude}`` with ``:pyobject:``, or
``rlteach.book.show(...)``). These tests fail, listing the offenders, when
any of the four drifts from the others.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

import pytest

from rlteach import book

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rlteach"
BOOK = ROOT / "book"
TESTS = ROOT / "tests"

LABEL = r"eq-[a-z0-9]+(?:-[a-z0-9]+)*"
BOOK_TAG = re.compile(rf"Book:\s*({LABEL})")
# `$$ ... $$ (eq-x)` (the closing line, or a one-line equation) and
# ```{math}  :label: eq-x
EQ_DEF = (
    re.compile(rf"\$\$\s*\(({LABEL})\)\s*$"),
    re.compile(rf"^\s*:label:\s*({LABEL})\s*$"),
)
EQ_REF = re.compile(rf"\{{eq\}}`({LABEL})`")
FENCE = re.compile(r"^\s*(```+|~~~+|:::+)\s*\{literalinclude\}\s+(\S+)")
PYOBJECT = re.compile(r"^\s*:pyobject:\s*(\S+)")
SHOW = re.compile(r"\bshow\(\s*['\"]?([A-Za-z_][\w.]*)")

SYNTAX = "label an equation as\n\n    $$\n    y = ...\n    $$ (eq-td-target)\n"


# --------------------------------------------------------------------------
# what the code says


def _qualnames(tree: ast.Module):
    """(qualname, node) of every class, function and method."""
    stack = [("", tree)]
    while stack:
        prefix, node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(
                child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef
            ):
                name = f"{prefix}{child.name}"
                yield name, child
                stack.append((f"{name}.", child))


def code_labels() -> dict[str, list[tuple[str, str]]]:
    """label -> [(file, qualname)] of every ``Book: eq-...`` docstring."""
    out: dict[str, list[tuple[str, str]]] = defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        rel = path.relative_to(ROOT).as_posix()
        for label in BOOK_TAG.findall(ast.get_docstring(tree) or ""):
            out[label].append((rel, "<module>"))
        for name, node in _qualnames(tree):
            for label in BOOK_TAG.findall(ast.get_docstring(node) or ""):
                out[label].append((rel, name))
    return dict(out)


def objects_in(path: Path) -> set[str]:
    """Qualified names of the classes and functions defined in a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {name for name, _ in _qualnames(tree)}


def test_names() -> set[str]:
    names = set()
    for path in TESTS.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if node.name.startswith("test_"):
                    names.add(node.name)
    return names


test_names.__test__ = False  # a helper, not a test


# --------------------------------------------------------------------------
# what the book says


def pages(book_dir: Path = BOOK) -> list[Path]:
    """The book's pages: the files of the toc that exist."""
    out = []
    for entry in book.toc_entries(book_dir):
        path = book_dir / f"{entry}.md"
        if path.is_file():
            out.append(path)
    return out


def equation_defs(path: Path) -> list[tuple[str, int]]:
    """(label, line) of each labelled equation in a page."""
    found = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
        for rx in EQ_DEF:
            m = rx.search(line)
            if m:
                found.append((m.group(1), n + 1))
    return found


def literalincludes(path: Path) -> list[tuple[str, str | None, int]]:
    """(file, pyobject or None, line) of each ``{literalinclude}``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found = []
    for n, line in enumerate(lines):
        m = FENCE.match(line)
        if not m:
            continue
        obj = None
        for option in lines[n + 1 : n + 12]:
            if not option.strip().startswith(":"):
                break
            p = PYOBJECT.match(option)
            if p:
                obj = p.group(1)
        found.append((m.group(2), obj, n + 1))
    return found


def shown_names(path: Path) -> set[str]:
    """Names of the objects a page shows: ``:pyobject:`` and ``show(...)``
    (for ``show(rlteach.targets.td_target)``, ``td_target``)."""
    names = {obj for _, obj, _ in literalincludes(path) if obj}
    text = path.read_text(encoding="utf-8")
    names |= {m.rsplit(".", 1)[-1] for m in SHOW.findall(text)}
    return names


def _rel(path: Path, book_dir: Path = BOOK) -> str:
    return f"book/{path.relative_to(book_dir).as_posix()}"


def _where(funcs: list[tuple[str, str]]) -> str:
    return ", ".join(f"{name} ({file})" for file, name in funcs)


def _fail_if(offenders, header: str) -> None:
    """Fail with ``header`` and one line per offender (no traceback)."""
    if offenders:
        pytest.fail(header + "\n" + "\n".join(offenders), pytrace=False)


# --------------------------------------------------------------------------
# the checks: each returns one line per offender


def _defined(book_dir: Path) -> set[str]:
    return {label for p in pages(book_dir) for label, _ in equation_defs(p)}


def unlabelled_code_labels(book_dir: Path, labels: dict) -> list[str]:
    """``Book:`` labels with no labelled equation in the book."""
    defined = _defined(book_dir)
    return [
        f"  {label}: {_where(funcs)}"
        for label, funcs in sorted(labels.items())
        if label not in defined
    ]


def untested_code_labels(labels: dict, names: set[str]) -> list[str]:
    """``Book:`` labels with no ``test_eq_<label>*`` test."""
    out = []
    for label, funcs in sorted(labels.items()):
        prefix = "test_eq_" + label[3:].replace("-", "_")
        if not any(n == prefix or n.startswith(prefix + "_") for n in names):
            out.append(
                f"  {label}: add `def {prefix}_...` for {_where(funcs)}"
            )
    return out


def unshown_implementations(book_dir: Path, labels: dict) -> list[str]:
    """Labelled equations the library implements whose page shows none of
    the functions carrying the label."""
    out = []
    for page in pages(book_dir):
        shown = shown_names(page)
        for label, line in equation_defs(page):
            funcs = labels.get(label)
            if not funcs:
                continue  # a derivation step the library does not implement
            names = {name for _, name in funcs}
            names |= {name.split(".")[0] for name in names}
            if not shown & names:
                file, name = funcs[-1]
                out.append(
                    f"  {_rel(page, book_dir)}:{line} {label} is implemented "
                    f"by {_where(funcs)}; show one of them in this page, "
                    f"e.g.\n      ```{{literalinclude}} ../{file}\n"
                    f"      :pyobject: {name}\n      ```"
                )
    return out


def shown_without_equation(book_dir: Path, labels: dict) -> list[str]:
    """Shown functions carrying a ``Book:`` label no page defines."""
    by_name = defaultdict(set)
    for label, funcs in labels.items():
        for _, name in funcs:
            by_name[name].add(label)
    defined = _defined(book_dir)
    out = []
    for page in pages(book_dir):
        for name in sorted(shown_names(page)):
            for label in sorted(by_name.get(name, ())):
                if label not in defined:
                    out.append(
                        f"  {_rel(page, book_dir)} shows {name} (Book: "
                        f"{label}) but no page labels {label}"
                    )
    return out


def duplicate_labels(book_dir: Path) -> list[str]:
    where = defaultdict(list)
    for page in pages(book_dir):
        for label, line in equation_defs(page):
            where[label].append(f"{_rel(page, book_dir)}:{line}")
    return [
        f"  {label}: {', '.join(places)}"
        for label, places in sorted(where.items())
        if len(places) > 1
    ]


def dangling_references(book_dir: Path) -> list[str]:
    defined = _defined(book_dir)
    out = []
    for page in pages(book_dir):
        lines = page.read_text(encoding="utf-8").splitlines()
        for n, line in enumerate(lines):
            for label in EQ_REF.findall(line):
                if label not in defined:
                    out.append(
                        f"  {_rel(page, book_dir)}:{n + 1} {{eq}}`{label}`"
                    )
    return out


def broken_includes(book_dir: Path) -> list[str]:
    out = []
    for page in pages(book_dir):
        for file, obj, line in literalincludes(page):
            target = (page.parent / file).resolve()
            here = f"  {_rel(page, book_dir)}:{line}"
            if not target.is_file():
                out.append(f"{here} {file} does not exist")
            elif obj and target.suffix == ".py":
                if obj not in objects_in(target):
                    out.append(f"{here} {file} defines no {obj!r}")
    return out


# --------------------------------------------------------------------------
# the book and the library


def test_every_code_label_is_an_equation_in_the_book():
    missing = unlabelled_code_labels(BOOK, code_labels())
    _fail_if(
        missing,
        f"{len(missing)} label(s) cited in rlteach/ docstrings "
        "(`Book: eq-...`) have no labelled equation in any page of "
        f"book/_toc.yml; {SYNTAX}missing:",
    )


def test_every_code_label_has_a_test():
    _fail_if(
        untested_code_labels(code_labels(), test_names()),
        "labels with no test named after them under tests/ "
        "(label eq-a-b -> test_eq_a_b_*):",
    )


def test_implemented_equations_show_their_function():
    _fail_if(
        unshown_implementations(BOOK, code_labels()),
        "equations implemented in rlteach/ whose page never shows the "
        "implementing function ({literalinclude} :pyobject: or show()):",
    )


def test_every_shown_labelled_function_has_its_equation():
    _fail_if(
        shown_without_equation(BOOK, code_labels()),
        "pages show functions whose equation no page labels:",
    )


def test_each_equation_label_is_defined_once():
    _fail_if(duplicate_labels(BOOK), "equation labels defined more than once:")


def test_equation_references_resolve():
    _fail_if(
        dangling_references(BOOK),
        "references to equations that no page labels:",
    )


def test_literalincludes_point_at_real_objects():
    _fail_if(
        broken_includes(BOOK),
        "{literalinclude} paths are relative to the page (e.g. "
        "../rlteach/targets.py); broken ones:",
    )


# --------------------------------------------------------------------------
# the scanners themselves


def test_scanners_find_labels_references_and_includes(tmp_path):
    page = tmp_path / "01_x.md"
    page.write_text(
        "$$\ny = r\n$$ (eq-td-target)\n\n"
        "$$ z = 1 $$ (eq-one-line)\n\n"
        "```{math}\n:label: eq-math-directive\nx\n```\n\n"
        "See {eq}`eq-td-target`.\n\n"
        "```{literalinclude} ../rlteach/targets.py\n"
        ":pyobject: td_target\n```\n\n"
        "```{code-cell} ipython3\nshow(rlteach.nets.noisy.NoisyLinear)\n"
        "book.show('rlteach.targets.soft_update')\n```\n"
    )
    assert equation_defs(page) == [
        ("eq-td-target", 3),
        ("eq-one-line", 5),
        ("eq-math-directive", 8),
    ]
    assert EQ_REF.findall(page.read_text()) == ["eq-td-target"]
    assert literalincludes(page) == [
        ("../rlteach/targets.py", "td_target", 14)
    ]
    assert shown_names(page) == {"td_target", "NoisyLinear", "soft_update"}


def test_code_labels_include_known_functions():
    labels = code_labels()
    assert ("rlteach/targets.py", "td_target") in labels["eq-td-target"]
    assert all(re.fullmatch(LABEL, label) for label in labels)


# --------------------------------------------------------------------------
# the checks catch drift (on a small book written here)

TOC = (
    "format: jb-book\nroot: intro\nchapters:\n  - file: 01_x\n  - file: 02_y\n"
)


def _book(tmp_path: Path, ch1: str, ch2: str = "# Y\n") -> Path:
    root = tmp_path / "book"
    root.mkdir()
    (tmp_path / "rlteach").symlink_to(PACKAGE)
    (root / "_toc.yml").write_text(TOC)
    (root / "intro.md").write_text("# Intro\n")
    (root / "01_x.md").write_text(ch1)
    (root / "02_y.md").write_text(ch2)
    return root


GOOD = (
    "# X\n\n$$\ny = r + \\gamma \\max Q\n$$ (eq-td-target)\n\n"
    "Code for {eq}`eq-td-target`:\n\n"
    "```{literalinclude} ../rlteach/targets.py\n:pyobject: td_target\n```\n"
)
LABELS = {"eq-td-target": [("rlteach/targets.py", "td_target")]}


def test_checks_pass_on_a_consistent_book(tmp_path):
    root = _book(tmp_path, GOOD)
    assert unlabelled_code_labels(root, LABELS) == []
    assert untested_code_labels(LABELS, {"test_eq_td_target_x"}) == []
    assert unshown_implementations(root, LABELS) == []
    assert shown_without_equation(root, LABELS) == []
    assert duplicate_labels(root) == []
    assert dangling_references(root) == []
    assert broken_includes(root) == []


def test_checks_catch_each_kind_of_drift(tmp_path):
    bad = (
        "# X\n\n$$\ny = r\n$$ (eq-td-target)\n\n$$ y $$ (eq-soft-value)\n\n"
        "{eq}`eq-nowhere`\n\n"
        "```{literalinclude} ../rlteach/targets.py\n:pyobject: no_such\n```\n"
        "\n```{literalinclude} ../rlteach/nofile.py\n```\n"
    )
    root = _book(tmp_path, bad, "# Y\n\n$$ y $$ (eq-td-target)\n")
    labels = dict(LABELS)
    labels["eq-polyak"] = [("rlteach/targets.py", "soft_update")]
    labels["eq-soft-value"] = [("rlteach/soft.py", "soft_value")]
    assert [
        s.split(":")[0].strip() for s in unlabelled_code_labels(root, labels)
    ] == ["eq-polyak"]
    assert "test_eq_polyak" in "".join(
        untested_code_labels(labels, {"test_eq_td_target_a"})
    )
    # test_eq_td_target3 is not a test of eq-td-target
    assert untested_code_labels(LABELS, {"test_eq_td_target3"}) != []
    unshown = unshown_implementations(root, labels)
    assert len(unshown) == 3  # eq-td-target twice, eq-soft-value once
    assert "book/01_x.md:5 eq-td-target" in unshown[0]
    assert duplicate_labels(root) == [
        "  eq-td-target: book/01_x.md:5, book/02_y.md:3"
    ]
    assert dangling_references(root) == ["  book/01_x.md:9 {eq}`eq-nowhere`"]
    broken = broken_includes(root)
    assert len(broken) == 2
    assert "defines no 'no_such'" in broken[0]
    assert "nofile.py does not exist" in broken[1]


def test_a_shown_function_needs_its_equation(tmp_path):
    page = (
        "# X\n\n```{code-cell} ipython3\nfrom rlteach import book, targets\n"
        "book.show(targets.soft_update)\n```\n"
    )
    root = _book(tmp_path, page)
    labels = {"eq-polyak": [("rlteach/targets.py", "soft_update")]}
    assert shown_without_equation(root, labels) == [
        "  book/01_x.md shows soft_update (Book: eq-polyak) but no page "
        "labels eq-polyak"
    ]
