"""Command line: ``asv-safety run SCENARIO [--mode M] [--out DIR] [--seed N]``.

Bad input (unreadable file, unknown key, unsafe start, invalid value, unknown
mode) exits with status 2 and one line on stderr, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from . import limits
from ._files import check_output_dir, safe_file_name
from .errors import AsvSafetyError
from .scenario import MODES

__all__ = ["main"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line (the caller prints it)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="asv-safety", description="Safe robust motion planning for surface vessels.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="simulate one scenario and write summary.json, trajectory.csv, trajectory.png")
    run.add_argument("scenario", type=Path, help="scenario TOML file")
    run.add_argument("--mode", choices=MODES, help="controller mode (default: the scenario's)")
    run.add_argument("--out", type=Path, default=None, help="output folder (default: results/<scenario name>)")
    run.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    run.add_argument("--no-plot", action="store_true", help="skip trajectory.png")

    cmp_ = sub.add_parser("compare", help="run several modes on the same scenario and seed, side by side")
    cmp_.add_argument("scenario", type=Path, help="scenario TOML file")
    cmp_.add_argument("--modes", type=_modes, default=list(MODES),
                      help=f"comma-separated modes (default: {','.join(MODES)})")
    cmp_.add_argument("--out", type=Path, default=None, help="output folder (default: results/<scenario>-compare)")
    cmp_.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    cmp_.add_argument("--t-max", type=float, default=None, help="override simulation.t_max (s)")
    cmp_.add_argument("--no-plot", action="store_true", help="skip the figures")

    bench = sub.add_parser("bench", help="time every mode and QP backend on the same recorded states")
    bench.add_argument("scenario", type=Path, help="scenario TOML file")
    bench.add_argument("--every", type=int, default=2, help="replay every n-th recorded state")
    bench.add_argument("--grid-every", type=int, default=20, help="states for the 400-point grid")
    bench.add_argument("--no-grid", action="store_true", help="skip the grid min-max")
    bench.add_argument("--no-peer", action="store_true", help="skip the do-mpc peer")
    bench.add_argument("--out", type=Path, default=Path("results") / "bench", help="output folder")
    bench.add_argument("--docs", type=Path, default=None, help="also write this performance.md")

    camp = sub.add_parser("campaign", help="randomized Monte Carlo episodes in parallel, resumable")
    camp.add_argument("scenario", type=Path, help="base scenario TOML file")
    camp.add_argument("--mode", choices=MODES, default=None, help="controller mode (default: the scenario's)")
    camp.add_argument("--episodes", type=int, default=20, help="number of episodes")
    camp.add_argument("--jobs", type=int, default=1, help="parallel workers")
    camp.add_argument("--seed", type=int, default=0, help="campaign seed (episodes derive theirs from it)")
    camp.add_argument("--flow-offset", type=float, default=0.0,
                      help="amplitude of a random uniform flow offset per episode (N), kept within the bound")
    camp.add_argument("--t-max", type=float, default=None, help="override simulation.t_max (s)")
    camp.add_argument("--out", type=Path, default=None, help="output folder (default: results/<scenario>-campaign)")
    camp.add_argument("--resume", action="store_true", help="keep the finished episodes in --out, run the rest")
    camp.add_argument("--backend", choices=("loky", "threading", "dask"), default="loky", help="joblib backend")
    camp.add_argument("--scheduler", default=None, help="Dask scheduler address (with --backend dask)")
    camp.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _out(args: argparse.Namespace, name: str, suffix: str = "") -> Path:
    """``--out``, or ``results/<name><suffix>`` with the scenario name made a safe file name."""
    return args.out if args.out is not None else Path("results") / (safe_file_name(name) + suffix)


def _cmd_campaign(args: argparse.Namespace) -> int:
    from .campaign import aggregate_markdown, run_campaign
    from .scenario import load_scenario

    if not (1 <= args.episodes <= limits.MAX_EPISODES and 1 <= args.jobs <= limits.MAX_JOBS):
        raise _UsageError(f"--episodes must lie in [1, {limits.MAX_EPISODES}] and --jobs in [1, {limits.MAX_JOBS}]")
    if args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    if args.flow_offset < 0:
        raise _UsageError(f"--flow-offset must be >= 0, got {args.flow_offset}")
    if args.scheduler and args.backend != "dask":
        raise _UsageError("--scheduler needs --backend dask")
    scenario = load_scenario(args.scenario)
    mode = args.mode or scenario.controller.mode
    out = check_output_dir(_out(args, scenario.name, f"-campaign-{mode}"))
    agg = run_campaign(scenario, mode, args.episodes, out, jobs=args.jobs, seed=args.seed, resume=args.resume,
                       flow_offset=args.flow_offset, t_max=args.t_max, backend=args.backend,
                       scheduler=args.scheduler, progress=not args.no_progress)
    print(aggregate_markdown(agg), end="")
    print(f"-> {out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import performance_markdown, run_benchmark, write_report
    from .scenario import load_scenario

    if args.every < 1 or args.grid_every < 1:
        raise _UsageError("--every and --grid-every must be >= 1")
    scenario = load_scenario(args.scenario)
    check_output_dir(args.out)
    report = run_benchmark(scenario, every=args.every, grid_every=args.grid_every, include_grid=not args.no_grid,
                           include_peer=not args.no_peer)
    write_report(report, args.out, args.docs)
    print(performance_markdown(report))
    return 0


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if not modes or bad:
        raise argparse.ArgumentTypeError(f"unknown mode {bad[0] if bad else text!r} (choose from {', '.join(MODES)})")
    return modes


def _cmd_compare(args: argparse.Namespace) -> int:
    from .compare import compare
    from .scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.seed is not None and args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    if args.t_max is not None and not args.t_max > 0:
        raise _UsageError(f"--t-max must be positive, got {args.t_max}")
    out = check_output_dir(_out(args, scenario.name, "-compare"))
    results = compare(scenario, args.modes, seed=args.seed, out_dir=out, t_max=args.t_max, plot=not args.no_plot)
    for r in results:
        s = r.summary()
        print(f"{r.mode:>10}: {_summary_line(s)}")
    print(f"-> {out}")
    return 0


def _summary_line(s: dict) -> str:
    """The headline metrics of a run's summary, one line (``-`` where a metric does not apply)."""
    def f(key: str, spec: str) -> str:
        v = s[key]
        return "-" if v is None else (str(v) if isinstance(v, bool) else format(v, spec))

    return (f"safe={s['safe']} reached_goal={s['reached_goal']} time_to_goal={f('time_to_goal', '.1f')} "
            f"min_h_obstacle={f('min_h_obstacle', '.4f')} min_h_border={f('min_h_border', '.4f')} "
            f"solve_ms_median={f('solve_ms_median', '.2f')}")


def _cmd_run(args: argparse.Namespace) -> int:
    from .io import write_run
    from .scenario import load_scenario
    from .simulation import simulate

    scenario = load_scenario(args.scenario)
    mode = args.mode or scenario.controller.mode
    if args.seed is not None and args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    out = check_output_dir(_out(args, scenario.name))
    result = simulate(scenario, mode=mode, seed=args.seed)
    summary = write_run(result, out, plot=not args.no_plot)
    print(f"{scenario.name} / {mode}: {_summary_line(summary)} -> {out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``asv-safety`` and ``python -m asv_safety``."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
        commands = {"run": _cmd_run, "compare": _cmd_compare, "bench": _cmd_bench, "campaign": _cmd_campaign}
        return commands[args.command](args)
    except _UsageError as exc:
        print(f"asv-safety: error: {exc}", file=sys.stderr)
        return 2
    except AsvSafetyError as exc:
        print(f"asv-safety: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("asv-safety: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
