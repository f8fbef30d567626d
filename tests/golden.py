"""Golden closed-loop trajectories: the runs the test-suite compares against, and how to regenerate them.

``python -m tests.golden`` (from the repository root) re-runs every case and overwrites
``tests/data/closed_loop_golden.npz``. Do this only when a change alters the numerics on
purpose, and say why in its commit: the test exists to catch the changes that do so by accident.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from asv_safety import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "closed_loop_golden.npz"
SCENARIOS = ("paper", "narrows", "slalom")
MODES = ("filter", "mpc-cbf", "rmpc-cbf")
FIELDS = ("t", "x", "x_hat", "w_hat", "F")


def golden_scenario(name: str):
    """The case's scenario as shipped: seed 0, estimator on, deadline not enforced (the default)."""
    sc = load_scenario(ROOT / "configs" / f"{name}.toml")
    return sc.replace(controller=dataclasses.replace(sc.controller, realtime=False))


def run_case(name: str, mode: str, t_max: float | None = None) -> dict[str, np.ndarray]:
    """The arrays of one case (optionally cut at ``t_max``)."""
    res = simulate(golden_scenario(name), mode=mode, seed=0, t_max=t_max)
    return {f: getattr(res, f) for f in FIELDS}


def regenerate(path: Path = GOLDEN) -> None:
    """Run every case in full and write the reference file."""
    out = {}
    for name in SCENARIOS:
        for mode in MODES:
            for f, v in run_case(name, mode).items():
                out[f"{name}/{mode}/{f}"] = v
            print(f"{name}/{mode}", flush=True)
    np.savez_compressed(path, **out)


if __name__ == "__main__":
    regenerate(Path(sys.argv[1]) if len(sys.argv) > 1 else GOLDEN)
