from __future__ import annotations

from pathlib import Path

import pytest

from asv_safety import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def paper():
    return load_scenario(CONFIGS / "paper.toml")


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT
