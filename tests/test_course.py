"""The book as a course: objectives, tagged exercises with solutions that
only the instructors' build shows, key-equation and algorithm boxes that
match the chapters and the library, and the prerequisite map."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from rlteach import book, course

ROOT = Path(__file__).resolve().parents[1]
BOOK = ROOT / "book"
CHAPTERS = book.chapter_entries(BOOK)
SOLUTIONS = BOOK / book.SOLUTIONS
HEADER = (BOOK / "01_dqn.md").read_text(encoding="utf-8").split("\n# ")[0]


def _text(chapter: str) -> str:
    return (BOOK / f"{chapter}.md").read_text(encoding="utf-8")


# --------------------------------------------------------------------------
# objectives


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_chapter_opens_with_learning_objectives(chapter):
    text = _text(chapter)
    boxes = [
        (t, b)
        for t, b in course.admonitions(text)
        if t == "Learning objectives"
    ]
    assert len(boxes) == 1, f"{chapter}: one 'Learning objectives' box"
    body = boxes[0][1]
    assert ":class: tip learning-objectives" in body
    items = re.findall(r"^- ", body, re.M)
    assert 3 <= len(items) <= 5, f"{chapter}: {len(items)} objectives"
    # after the title, before the first section
    title = re.search(r"^# ", text, re.M).start()
    first_section = re.search(r"^## ", text, re.M).start()
    assert title < text.index("Learning objectives") < first_section


# --------------------------------------------------------------------------
# exercises and their solutions


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_every_exercise_is_tagged(chapter):
    items = course.exercises(_text(chapter))
    assert len(items) >= 3, f"{chapter} has {len(items)} exercises"
    for k, item in enumerate(items, 1):
        tag = course.EXERCISE_TAG.match(item)
        assert tag, (
            f"{chapter} exercise {k} does not start with a tag such as "
            f"'*(difficulty 2, 30 min)*': {item[:60]!r}"
        )
        assert 5 <= int(tag["minutes"]) <= 600
        several = re.search(r"\b(three|four|five|[3-9]) seeds\b", item)
        if several:
            assert tag["runs"], (
                f"{chapter} exercise {k} asks for several seeds: its tag "
                "must say what the runs cost ('; runs: ...')"
            )


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_every_exercise_has_a_solution(chapter):
    path = SOLUTIONS / f"{chapter}.md"
    assert path.is_file(), f"no solutions page book/solutions/{chapter}.md"
    assert book.is_notebook(path), f"{path.name}: no jupytext MyST header"
    text = path.read_text(encoding="utf-8")
    n = len(course.exercises(_text(chapter)))
    found = [int(k) for k in re.findall(r"^## Solution (\d+)\b", text, re.M)]
    assert found == list(range(1, n + 1)), (chapter, found, n)


def test_the_student_book_reads_no_solutions():
    entries = book.toc_entries(BOOK)
    assert not [e for e in entries if e.startswith(book.SOLUTIONS)]
    config = book._load_yaml(BOOK / "_config.yml")
    assert book.SOLUTIONS in config["exclude_patterns"]
    for entry in entries:
        text = (BOOK / f"{entry}.md").read_text(encoding="utf-8")
        assert not re.search(r"^## Solution \d", text, re.M), entry
        assert "solutions/" not in text or entry == "course", entry
    # the instructors' toc is the student one plus the solution pages
    toc = book.solutions_toc(BOOK)
    assert toc["parts"][:-1] == book._load_yaml(BOOK / "_toc.yml")["parts"]
    assert [c["file"] for c in toc["parts"][-1]["chapters"]] == [
        f"solutions/{c}" for c in CHAPTERS
    ]


SOLUTION_PAGE = (
    HEADER
    + """
# Solutions to chapter 1

## Solution 1

```{code-cell} ipython3
print("the answer is", 6 * 7)
```
"""
)
CHAPTER_PAGE = (
    HEADER
    + """
# A chapter

## Exercises

1. *(difficulty 1, 5 min)* What is six times seven?
"""
)


def test_solutions_reach_the_instructors_build_only(tmp_path, capsys):
    root = tmp_path / "book"
    (root / "solutions").mkdir(parents=True)
    (root / "_config.yml").write_text(
        (BOOK / "_config.yml").read_text(encoding="utf-8")
    )
    (root / "_toc.yml").write_text(
        "format: jb-book\nroot: intro\nparts:\n  - caption: Part\n"
        "    chapters:\n      - file: 01_demo\n"
    )
    (root / "intro.md").write_text("# Intro\n")
    (root / "01_demo.md").write_text(CHAPTER_PAGE)
    (root / "solutions" / "01_demo.md").write_text(SOLUTION_PAGE)
    assert book.main(["--book", str(root), "--solutions"]) == 0
    instructors = root / "_build" / "html-solutions"
    page = (instructors / "solutions" / "01_demo.html").read_text()
    assert "the answer is 42" in page  # executed in the solutions build
    assert (
        "Solutions (instructors only)"
        in (instructors / "intro.html").read_text()
    )
    assert book.main(["--book", str(root), "--no-execute"]) == 0
    student = root / "_build" / "html"
    assert (student / "01_demo.html").is_file()
    assert not (student / "solutions").exists()
    leaked = [
        p.name
        for p in student.rglob("*")
        if p.is_file()
        and p.suffix in (".html", ".js", ".txt", ".ipynb", ".md")
        and re.search("the answer is|Solution 1", p.read_text(errors="ignore"))
    ]
    assert not leaked, f"solution text in the student build: {leaked}"


@pytest.mark.slow
@pytest.mark.parametrize("chapter", CHAPTERS)
def test_solutions_execute(chapter):
    path = SOLUTIONS / f"{chapter}.md"
    if not path.is_file():
        pytest.fail(f"book/solutions/{chapter}.md is missing", pytrace=False)
    try:
        book.execute(path, timeout=book.CHAPTER_TIMEOUT, cwd=BOOK)
    except book.ChapterError as exc:
        pytest.fail(str(exc), pytrace=False)


# --------------------------------------------------------------------------
# key equations and algorithm boxes


def _resolves(name: str) -> bool:
    try:
        book._resolve(name)
    except Exception:  # noqa: BLE001 - any failure means "does not exist"
        return False
    return True


@pytest.mark.parametrize("chapter", course.ALGORITHM_CHAPTERS)
def test_key_equations_box_lists_the_chapters_labels(chapter):
    text = _text(chapter)
    listed = course.key_equations_listed(text)
    assert listed is not None, f"{chapter}: no 'Key equations' box"
    own = course.labelled_equations(text)
    if own:
        assert listed == own, (
            f"{chapter}: the Key equations box lists {listed}, the chapter "
            f"labels {own}"
        )
    else:  # Rainbow labels nothing: it lists the equations it combines
        every = {
            label
            for c in CHAPTERS
            for label in course.labelled_equations(_text(c))
        }
        assert listed and set(listed) <= every
    # the box sits at the end of the chapter, after the exercises
    assert text.rindex("Key equations") > text.index("## Exercises")


@pytest.mark.parametrize("chapter", course.ALGORITHM_CHAPTERS)
def test_key_equations_name_the_functions_that_implement_them(chapter):
    citing = course.functions_citing()
    text = _text(chapter)
    body = [b for t, b in course.admonitions(text) if t == "Key equations"]
    for line in body[0].splitlines():
        label = re.match(r"- \{eq\}`(eq-[a-z0-9-]+)`", line)
        if not label:
            continue
        names = course.library_names(line)
        implemented = citing.get(label[1], [])
        if implemented:
            assert set(names) & set(implemented), (
                f"{chapter}: {label[1]} is implemented by {implemented}; "
                "its line in the Key equations box names none of them"
            )
        for name in names:
            assert name in implemented, (
                f"{chapter}: {name} does not cite {label[1]} in its docstring"
            )


@pytest.mark.parametrize("chapter", course.ALGORITHM_CHAPTERS)
def test_algorithm_box_names_library_objects_that_exist(chapter):
    text = _text(chapter)
    algos = [
        b for t, b in course.admonitions(text) if t.startswith("Algorithm:")
    ]
    assert len(algos) == 1, f"{chapter}: one 'Algorithm: ...' box"
    names = course.library_names(algos[0])
    assert len(names) >= 2, f"{chapter}: the algorithm names no functions"
    missing = [n for n in names if not _resolves(n)]
    assert not missing, f"{chapter}: the algorithm box names {missing}"
    # every function the key equations name is a step of the algorithm
    # or of the chapter it builds on
    keys = [b for t, b in course.admonitions(text) if t == "Key equations"]
    for name in course.library_names(keys[0]):
        assert _resolves(name), name


def test_the_box_readers_see_what_is_written():
    text = (
        "# T\n\n```{admonition} Key equations\n:class: note\n\n"
        "- {eq}`eq-a`: a; `rlteach.targets.td_target`\n- {eq}`eq-b`: b\n"
        "```\n\n$$\nx\n$$ (eq-a)\n\n$$\ny\n$$ (eq-b)\n"
    )
    assert course.key_equations_listed(text) == ["eq-a", "eq-b"]
    assert course.labelled_equations(text) == ["eq-a", "eq-b"]
    assert course.library_names(text) == ["rlteach.targets.td_target"]
    assert course.key_equations_listed("# no box\n") is None
    assert not _resolves("rlteach.targets.no_such_target")
    assert course.functions_citing()["eq-td-target"] == [
        "rlteach.targets.td_target"
    ]


# --------------------------------------------------------------------------
# the prerequisite map


def test_prerequisites_cover_the_chapters_and_point_backwards():
    numbers = [int(c[:2]) for c in CHAPTERS]
    assert sorted(course.PREREQUISITES) == numbers
    assert sorted(course.TITLES) == numbers
    for n, before in course.PREREQUISITES.items():
        assert all(p < n for p in before), (n, before)
    edges = {(p, n) for n, ps in course.PREREQUISITES.items() for p in ps}
    # the chains the course is built on
    for edge in [(1, 3), (3, 9), (5, 9), (7, 9), (10, 11), (11, 12)]:
        assert edge in edges, edge
    assert (11, 13) in edges
    # every chapter is reachable from chapter 1
    reach = {1}
    for n in sorted(course.PREREQUISITES):
        if set(course.PREREQUISITES[n]) & reach:
            reach.add(n)
    assert reach == set(numbers)


def test_prerequisite_map_draws_every_chapter(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    fig = course.draw_prerequisites()
    labels = [t.get_text() for t in fig.axes[0].texts]
    for n, title in course.TITLES.items():
        assert f"{n}. {title}" in labels
    arrows = [t for t in fig.axes[0].texts if getattr(t, "arrow_patch", None)]
    n_edges = sum(len(p) for p in course.PREREQUISITES.values())
    assert len(arrows) == n_edges
    fig.savefig(tmp_path / "map.png")
