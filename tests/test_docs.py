"""The documentation a new user meets: it runs as written and stands on its own."""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path

import pytest

from .conftest import ROOT


def _python_blocks(path):
    return re.findall(r"```python\n(.*?)```", (ROOT / path).read_text(), re.S)


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A fresh folder that sees the repository's configs/ (outputs land in the folder)."""
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_readme_python_block_runs_verbatim(workdir, capsys):
    blocks = _python_blocks("README.md")
    assert len(blocks) == 1
    code = blocks[0]
    for needle in ("make_estimator", "position_cov=", "controller.reset()", "shield(", "x_hat, w_hat ="):
        assert needle in code, needle  # where x_hat, w_hat come from, the covariance, reset, the shield
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("TIMEOUT safe=True")
    assert (workdir / "results" / "readme" / "result.npz").exists()


def test_readme_quickstart_is_two_commands():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quickstart", 1)[1].split("```", 2)[1]
    assert [line for line in quick.splitlines() if line.strip()] == ["make run", "make test"]


def test_tutorial_runs_as_written(workdir, capsys):
    blocks = _python_blocks("docs/tutorial.md")
    assert len(blocks) >= 8
    namespace = {"__name__": "tutorial"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/tutorial.md[{i}]", "exec"), namespace)
    out = capsys.readouterr().out
    assert "did you mean 'horizon'" in out and "stalled True" in out
    shown = re.search(r"without the shield: (-?[\d.]+) m, with it: (-?[\d.]+) m", out)
    assert float(shown.group(1)) < 0.0 < float(shown.group(2))  # the shield's point
    assert namespace["violations"] == 0
    assert (workdir / "results" / "tutorial" / "run.gif").exists()
    assert (workdir / "results" / "tutorial-compare" / "comparison.md").exists()


CITATION = re.compile(r"\bSPEC\b|(?i:(?<![a-z])the[ _]spec(?![a-z])|(?<![a-z])spec[ _]section|\bspec\.md\b)")


def test_docs_stand_on_their_own():
    """No file cites an internal specification: not in prose, not in a test's name."""
    offenders = []
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if not (d.startswith(".") or d in ("results", "build") or d.endswith(".egg-info"))]
        for name in files:
            path = Path(folder) / name
            if path.suffix in (".md", ".py", ".toml", ".txt", ".cfg") and name != "test_docs.py":
                if CITATION.search(path.read_text(encoding="utf-8", errors="replace")):
                    offenders.append(str(path.relative_to(ROOT)))
    assert not offenders
    assert CITATION.search("def test_paper_scenario_is_the_spec(paper):") and CITATION.search("SPEC section 4")
    assert not CITATION.search("as specified; format(v, spec); importlib.util.find_spec")


def test_packaging_license_and_one_version():
    import asv_safety

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    project = meta["project"]
    assert project["license"] == "MIT"  # an SPDX expression, not the deprecated table
    assert project["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert "version" not in project and "version" in project["dynamic"]
    attr = meta["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    module, name = attr.rsplit(".", 1)
    assert module == "asv_safety._version" and name == "__version__"
    # setuptools reads the attribute statically: a plain string literal in that file
    source = (ROOT / "src" / "asv_safety" / "_version.py").read_text()
    assert re.search(r'^__version__ = "([^"]+)"$', source, re.M).group(1) == asv_safety.__version__
    assert not re.search(r'__version__\s*=', (ROOT / "src" / "asv_safety" / "__init__.py").read_text())
    assert any(r.startswith("setuptools>=77") for r in meta["build-system"]["requires"])
    assert "gymnasium>=1.0" in project["optional-dependencies"]["gym"]
    assert "gym" in project["optional-dependencies"]["test"][-1]
