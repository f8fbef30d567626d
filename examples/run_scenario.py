"""Simulate a scenario file and write the run's files, as ``asv-safety run`` does.

Run: ``python examples/run_scenario.py [--scenario configs/paper.toml] [--mode mpc-cbf] [--out results/example]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from asv_safety import load_scenario, simulate
from asv_safety.io import write_run

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    parser.add_argument("--mode", default=None)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--t-max", type=float, default=None)
    parser.add_argument("--out", default=str(ROOT / "results" / "example"))
    args = parser.parse_args(argv)

    scenario = load_scenario(args.scenario)
    result = simulate(scenario, mode=args.mode, seed=args.seed, t_max=args.t_max)
    summary = write_run(result, args.out)
    print(result.headline())
    for key in ("mode", "outcome", "safe", "reached_goal", "stalled", "time_to_goal", "min_clearance_obstacle",
                "min_clearance_border", "solve_ms_median", "solve_ms_p95", "fallbacks", "slack_steps"):
        print(f"{key:>16}: {summary[key]}")
    return summary


if __name__ == "__main__":
    main()
