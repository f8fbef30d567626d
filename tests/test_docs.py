"""The documentation a new user meets: it runs as written and stands on its own."""

from __future__ import annotations

import re
import tomllib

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


def test_docs_stand_on_their_own():
    offenders = []
    for folder in ("configs", "docs", "src", "examples", "tests", "benchmarks"):
        for path in (ROOT / folder).rglob("*"):
            if path.is_file() and path.suffix in (".md", ".py", ".toml") and path.name != "test_docs.py":
                if re.search(r"\bSPEC\b", path.read_text(encoding="utf-8")):
                    offenders.append(str(path.relative_to(ROOT)))
    for name in ("README.md", "CHANGELOG.md"):
        if re.search(r"\bSPEC\b", (ROOT / name).read_text()):
            offenders.append(name)
    assert not offenders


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
