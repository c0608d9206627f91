"""``rlteach lab`` without a browser: its settings make JupyterLab open
chapters as notebooks, and a chapter that JupyterLab opens, runs and
saves through jupytext is written back byte for byte.

tests/test_browser.py does the same in a real browser.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from rlteach import book, lab
from rlteach.errors import RLTeachError

ROOT = Path(__file__).resolve().parents[1]
BOOK = ROOT / "book"
CHAPTERS = book.chapter_entries(BOOK)


def _as_jupyterlab_leaves_it(model: dict) -> dict:
    """What JupyterLab sends back on save after running every cell: the
    kernelspec of the kernel it started (name, display_name, language,
    in that order), language_info, cell ids, outputs and counts."""
    from jupyter_client.kernelspec import KernelSpecManager

    spec = KernelSpecManager().get_kernel_spec("python3")
    nb = model["content"]
    nb["metadata"]["kernelspec"] = {
        "name": "python3",
        "display_name": spec.display_name,
        "language": spec.language,
    }
    nb["metadata"]["language_info"] = {
        "name": "python",
        "version": "3.11.7",
        "mimetype": "text/x-python",
        "file_extension": ".py",
    }
    count = 0
    for i, cell in enumerate(nb["cells"]):
        cell["id"] = f"cell-{i}"
        if cell["cell_type"] == "code":
            count += 1
            cell["execution_count"] = count
            cell["outputs"] = [
                {"output_type": "stream", "name": "stdout", "text": "hi\n"}
            ]
            cell["metadata"]["execution"] = {"iopub.status.idle": "now"}
    return model


@pytest.mark.parametrize("chapter", CHAPTERS)
def test_a_chapter_saved_by_jupyterlab_is_byte_identical(chapter, tmp_path):
    """Round trip through jupytext's contents manager (the one JupyterLab
    uses), with the book's jupytext.toml found as in book/."""
    from jupytext import TextFileContentsManager

    src = BOOK / f"{chapter}.md"
    shutil.copy(BOOK / "jupytext.toml", tmp_path / "jupytext.toml")
    shutil.copy(src, tmp_path / src.name)
    cm = TextFileContentsManager(root_dir=str(tmp_path))
    model = cm.get(src.name, content=True, type="notebook")
    assert model["content"]["nbformat"] == 4
    cm.save(_as_jupyterlab_leaves_it(model), src.name)
    saved = (tmp_path / src.name).read_bytes()
    committed = src.read_bytes()
    if saved != committed:
        import difflib

        diff = "".join(
            difflib.unified_diff(
                committed.decode().splitlines(True),
                saved.decode().splitlines(True),
                "committed",
                "saved",
                n=1,
            )
        )
        pytest.fail(
            f"saving {src.name} from JupyterLab would change it; fix the "
            "chapter's header or book/jupytext.toml:\n" + diff[:3000],
            pytrace=False,
        )


def test_the_round_trip_notices_an_edited_cell(tmp_path):
    """The comparison above can fail: an edit is written back."""
    from jupytext import TextFileContentsManager

    src = BOOK / f"{CHAPTERS[0]}.md"
    shutil.copy(BOOK / "jupytext.toml", tmp_path / "jupytext.toml")
    shutil.copy(src, tmp_path / src.name)
    cm = TextFileContentsManager(root_dir=str(tmp_path))
    model = _as_jupyterlab_leaves_it(cm.get(src.name, content=True))
    code = [c for c in model["content"]["cells"] if c["cell_type"] == "code"]
    code[0]["source"] += "\nx_edited = 1"
    cm.save(model, src.name)
    saved = (tmp_path / src.name).read_text()
    assert "x_edited = 1" in saved
    assert saved != src.read_text()


def test_the_book_settings_make_chapters_open_as_notebooks(monkeypatch):
    """JupyterLab's own settings loader, with rlteach lab's environment,
    sees Jupytext Notebook as the default viewer of .md files."""
    from jupyterlab_server.settings_utils import _get_overrides

    env = lab.lab_env(BOOK, base={})
    monkeypatch.setenv("JUPYTER_CONFIG_PATH", env["JUPYTER_CONFIG_PATH"])
    overrides, error = _get_overrides("/nonexistent-app-settings")
    assert not error
    viewers = overrides["@jupyterlab/docmanager-extension:plugin"][
        "defaultViewers"
    ]
    assert viewers["markdown"] == "Jupytext Notebook"
    monkeypatch.delenv("JUPYTER_CONFIG_PATH")
    overrides, _ = _get_overrides("/nonexistent-app-settings")
    assert "@jupyterlab/docmanager-extension:plugin" not in overrides or (
        "markdown"
        not in overrides["@jupyterlab/docmanager-extension:plugin"].get(
            "defaultViewers", {}
        )
    )


def test_lab_env_and_command():
    env = lab.lab_env(
        BOOK,
        base={"JUPYTER_CONFIG_PATH": "/mine", "RLTEACH_TEXT_PROGRESS": "1"},
    )
    assert env["JUPYTER_CONFIG_PATH"].split(":") == [
        str(BOOK / ".jupyter"),
        "/mine",
    ]
    assert "RLTEACH_TEXT_PROGRESS" not in env  # widget bars in Lab
    cmd = lab.command(BOOK, port=9999, token="t", browser=False)
    assert cmd[1:3] == ["-m", "jupyterlab"]
    assert f"--ServerApp.root_dir={BOOK}" in cmd
    assert "--ServerApp.port=9999" in cmd
    assert "--IdentityProvider.token=t" in cmd
    assert "--ServerApp.open_browser=False" in cmd
    json.loads(
        (
            BOOK / ".jupyter/labconfig/default_setting_overrides.json"
        ).read_text()
    )


def test_rlteach_lab_rejects_a_bad_port(capsys):
    from rlteach import cli

    with pytest.raises(RLTeachError, match="--port"):
        lab.main(["--port", "0"])
    assert cli.main(["lab", "--port", "70000"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --port") and "Traceback" not in err


def test_checkpoints_are_ignored_by_git():
    if not (ROOT / ".git").exists():
        pytest.fail("not a git checkout", pytrace=False)
    out = subprocess.run(
        [
            "git",
            "check-ignore",
            "-q",
            "book/.ipynb_checkpoints/x-checkpoint.md",
        ],
        cwd=ROOT,
    )
    assert out.returncode == 0


def test_no_code_cell_ends_by_printing_a_torch_generator():
    """``torch.manual_seed(0)`` as a cell's last line shows
    ``<torch._C.Generator at 0x...>`` on the page; assign it instead."""
    bad = []
    for chapter in CHAPTERS:
        path = BOOK / f"{chapter}.md"
        for cell in book.read_chapter(path).cells:
            lines = [s for s in cell.source.splitlines() if s.strip()]
            if cell.cell_type == "code" and lines:
                if re.match(r"torch\.(random\.)?manual_seed\(", lines[-1]):
                    bad.append(f"{path.name}: {lines[-1]}")
    assert not bad, "write `_ = torch.manual_seed(...)`:\n" + "\n".join(bad)
