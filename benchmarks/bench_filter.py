"""Benchmark: filter vs full RMPC-CBF vs baselines vs do-mpc, on the same recorded states.

Writes ``results/bench/bench.json``, prints the table and, with ``--docs``,
regenerates ``docs/performance.md``.

Run: ``python benchmarks/bench_filter.py [--scenario configs/paper.toml] [--every 2] [--docs]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from asv_safety import load_scenario
from asv_safety.bench import performance_markdown, run_benchmark, write_report

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    parser.add_argument("--every", type=int, default=2, help="replay every n-th recorded state")
    parser.add_argument("--grid-every", type=int, default=20, help="states for the slow 400-point grid")
    parser.add_argument("--no-grid", action="store_true")
    parser.add_argument("--no-peer", action="store_true", help="skip do-mpc")
    parser.add_argument("--out", default=str(ROOT / "results" / "bench"))
    parser.add_argument("--docs", action="store_true", help="rewrite docs/performance.md")
    args = parser.parse_args(argv)
    report = run_benchmark(load_scenario(args.scenario), every=args.every, grid_every=args.grid_every,
                           include_grid=not args.no_grid, include_peer=not args.no_peer)
    write_report(report, args.out, ROOT / "docs" / "performance.md" if args.docs else None)
    print(performance_markdown(report))
    return report


if __name__ == "__main__":
    main()
