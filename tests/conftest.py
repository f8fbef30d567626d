from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from asv_safety import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"

# the suite draws the same property examples on every machine and run (a CI result reproduces);
# HYPOTHESIS_PROFILE=explore draws fresh ones, to look for new counterexamples
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# the suite builds the nominal NLP of some forty scenarios, each its own compiled library (the
# weights are constants of the NLP), 10 to 20 s apiece on a clean machine; the interpreted solvers
# give the same answers to the last bit (tests/test_codegen.py builds and compares the compiled one)
os.environ.setdefault("ASV_SAFETY_COMPILE_NLP", "0")


@pytest.fixture(scope="session")
def paper():
    return load_scenario(CONFIGS / "paper.toml")


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


def no_budget(scenario):
    """The scenario with its deadline not enforced (the default, stated explicitly).

    Tests of formulations and closed-loop safety must not depend on the machine's speed; the
    ``realtime`` behaviour is tested by injection in ``test_reliability.py``.
    """
    import dataclasses

    return scenario.replace(controller=dataclasses.replace(scenario.controller, realtime=False))
