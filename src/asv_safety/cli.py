"""Command line: ``asv-safety run | compare | bench | campaign``.

Bad input (unreadable file, unknown key, unsafe start, invalid value, unknown
mode) exits with status 2 and one line on stderr, without a traceback. Warnings
and the library's log records (``asv_safety`` logger) are shown as one line each,
``asv-safety: warning: ...``, without source code, and without breaking a progress bar.
"""

from __future__ import annotations

import _thread
import argparse
import contextlib
import logging
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from . import limits
from ._files import check_output_dir, safe_file_name
from ._version import __version__
from .errors import AsvSafetyError, FallbackWarning
from .scenario import MODES

__all__ = ["main"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line (the caller prints it)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override one scenario setting, e.g. --set controller.horizon=20 (a TOML value; "
                        "checked like the file; repeatable)")


def _add_run(sub: Any) -> None:
    run = sub.add_parser("run", help="simulate one scenario and write summary.json, trajectory.csv, steps.csv, "
                         "trajectory.png")
    run.add_argument("scenario", type=Path, nargs="?", help="scenario TOML file (or --from DIR)")
    run.add_argument("--from", dest="from_dir", type=Path, default=None, metavar="DIR",
                     help="repeat the run saved in DIR (its summary.json holds the resolved scenario), or with "
                          "--episode an episode of the campaign in DIR")
    run.add_argument("--episode", type=int, default=None, metavar="N",
                     help="with --from a campaign folder: repeat its episode N alone")
    run.add_argument("--mode", choices=MODES, help="controller mode (default: the scenario's)")
    run.add_argument("--out", type=Path, default=None,
                     help="output folder (default: results/<scenario name>, or DIR-rerun with --from)")
    run.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    run.add_argument("--t-max", type=float, default=None, help="override simulation.t_max (s)")
    _add_set(run)
    run.add_argument("--no-plot", action="store_true", help="skip trajectory.png")
    run.add_argument("--animate", action="store_true",
                     help="also write animation.mp4 (with ffmpeg) or animation.gif (pillow)")


def _add_compare(sub: Any) -> None:
    cmp_ = sub.add_parser("compare", help="run several modes on the same scenario and seed, side by side")
    cmp_.add_argument("scenario", type=Path, help="scenario TOML file")
    cmp_.add_argument("--modes", type=_modes, default=list(MODES),
                      help=f"comma-separated modes, each optionally MODE:TABLE.KEY=VALUE (default: {','.join(MODES)})")
    cmp_.add_argument("--out", type=Path, default=None, help="output folder (default: results/<scenario>-compare)")
    cmp_.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    cmp_.add_argument("--t-max", type=float, default=None, help="override simulation.t_max (s)")
    cmp_.add_argument("--jobs", type=int, default=1, help="parallel worker processes")
    _add_set(cmp_)
    cmp_.add_argument("--no-plot", action="store_true", help="skip the figures")
    cmp_.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_bench(sub: Any) -> None:
    bench = sub.add_parser("bench", help="time every mode and QP backend on the same recorded states")
    bench.add_argument("scenario", type=Path, help="scenario TOML file")
    bench.add_argument("--every", type=int, default=2, help="replay every n-th recorded state")
    bench.add_argument("--grid-every", type=int, default=20, help="states for the 400-point grid")
    bench.add_argument("--no-grid", action="store_true", help="skip the grid min-max")
    bench.add_argument("--no-peer", action="store_true", help="skip the do-mpc peer")
    bench.add_argument("--out", type=Path, default=Path("results") / "bench", help="output folder")
    bench.add_argument("--docs", type=Path, default=None, help="also write this performance.md")


def _family(text: str) -> str:
    from .families import ALIASES, FAMILIES

    name = ALIASES.get(text, text)
    if name not in FAMILIES:
        raise argparse.ArgumentTypeError(f"unknown family {text!r} (choose from {', '.join(FAMILIES)}; "
                                         f"see --list-families)")
    return name


def _add_campaign(sub: Any) -> None:
    from .families import DEFAULT_FAMILY, family_lines

    camp = sub.add_parser("campaign", help="randomized Monte Carlo episodes in parallel, resumable",
                          formatter_class=argparse.RawDescriptionHelpFormatter,
                          epilog="families (--family; docs/reliability.md, Campaigns):\n" + "\n".join(
                              "  " + line for line in family_lines()))
    camp.add_argument("scenario", type=Path, nargs="?", help="base scenario TOML file")
    camp.add_argument("--mode", choices=MODES, default=None, help="controller mode (default: the scenario's)")
    camp.add_argument("--family", type=_family, default=DEFAULT_FAMILY,
                      help=f"how the episodes are randomized (default: {DEFAULT_FAMILY}; listed below)")
    camp.add_argument("--list-families", action="store_true", help="print the families, one line each, and exit")
    camp.add_argument("--episodes", type=int, default=20, help="number of episodes")
    camp.add_argument("--jobs", type=int, default=1, help="parallel workers")
    camp.add_argument("--seed", type=int, default=0, help="campaign seed (episodes derive theirs from it)")
    camp.add_argument("--flow-offset", type=float, default=0.0,
                      help="amplitude of a random uniform flow offset per episode (N), kept within the bound")
    camp.add_argument("--t-max", type=float, default=None, help="override simulation.t_max (s)")
    _add_set(camp)
    camp.add_argument("--out", type=Path, default=None, help="output folder (default: results/<scenario>-campaign)")
    camp.add_argument("--resume", action="store_true", help="keep the finished episodes in --out, run the rest")
    camp.add_argument("--backend", choices=("loky", "threading", "dask"), default="loky", help="joblib backend")
    camp.add_argument("--scheduler", default=None, help="Dask scheduler address (with --backend dask)")
    camp.add_argument("--no-progress", action="store_true", help="no progress bar")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="asv-safety", description="Safe robust motion planning for surface vessels.")
    parser.add_argument("--version", action="version", version=f"asv-safety {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (_add_run, _add_compare, _add_bench, _add_campaign):
        add(sub)
    return parser


def _out(args: argparse.Namespace, name: str, suffix: str = "") -> Path:
    """``--out``, or ``results/<name><suffix>`` with the scenario name made a safe file name."""
    return args.out if args.out is not None else Path("results") / (safe_file_name(name) + suffix)


def _check_common(args: argparse.Namespace) -> None:
    seed, t_max = getattr(args, "seed", None), getattr(args, "t_max", None)
    if seed is not None and seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {seed}")
    if t_max is not None and not t_max > 0:
        raise _UsageError(f"--t-max must be positive, got {t_max}")
    if not 1 <= getattr(args, "jobs", 1) <= limits.MAX_JOBS:
        raise _UsageError(f"--jobs must lie in [1, {limits.MAX_JOBS}], got {args.jobs}")


def _cmd_campaign(args: argparse.Namespace) -> int:
    from .campaign import aggregate_markdown, run_campaign
    from .families import DEFAULT_FAMILY
    from .scenario import load_scenario

    if args.list_families:
        from .families import family_lines

        print("\n".join(family_lines()))
        return 0
    if args.scenario is None:
        raise _UsageError("campaign needs a base scenario file (or --list-families)")
    if not 1 <= args.episodes <= limits.MAX_EPISODES:
        raise _UsageError(f"--episodes must lie in [1, {limits.MAX_EPISODES}], got {args.episodes}")
    if args.flow_offset < 0:
        raise _UsageError(f"--flow-offset must be >= 0, got {args.flow_offset}")
    if args.scheduler and args.backend != "dask":
        raise _UsageError("--scheduler needs --backend dask")
    scenario = load_scenario(args.scenario, args.settings)
    mode = args.mode or scenario.controller.mode
    family = "" if args.family == DEFAULT_FAMILY else f"-{args.family}"
    out = check_output_dir(_out(args, scenario.name, f"-campaign-{mode}{family}"))
    agg = run_campaign(scenario, mode, args.episodes, out, jobs=args.jobs, seed=args.seed, resume=args.resume,
                       flow_offset=args.flow_offset, t_max=args.t_max, backend=args.backend,
                       scheduler=args.scheduler, progress=not args.no_progress, family=args.family)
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
    bad = [m for m in modes if m.split(":")[0].strip() not in MODES]
    if not modes or bad:
        raise argparse.ArgumentTypeError(f"unknown mode {bad[0] if bad else text!r} (choose from {', '.join(MODES)})")
    return modes


def _cmd_compare(args: argparse.Namespace) -> int:
    from .compare import COMPARISON_FILES, compare
    from .result import summary_line
    from .scenario import load_scenario

    scenario = load_scenario(args.scenario, args.settings)
    out = check_output_dir(_out(args, scenario.name, "-compare"), files=COMPARISON_FILES)
    results = compare(scenario, args.modes, seed=args.seed, out_dir=out, t_max=args.t_max, plot=not args.no_plot,
                      jobs=args.jobs, progress=not args.no_progress)
    width = max(len(r.name) for r in results)
    for r in results:
        print(f"{r.name:>{width}}: {summary_line(r.summary())}")
    print(f"-> {out}")
    return 0


def _run_scenario(args: argparse.Namespace) -> Any:
    """The scenario of ``run``: the file's, or the resolved one saved in ``--from DIR``, with ``--set``."""
    from .io import read_summary
    from .scenario import apply_overrides, load_scenario, scenario_from_dict, scenario_to_dict

    if (args.scenario is None) == (args.from_dir is None):
        raise _UsageError("give a scenario file or --from DIR (one of them)")
    if args.episode is not None and args.from_dir is None:
        raise _UsageError("--episode needs --from a campaign folder")
    if args.scenario is not None:
        return load_scenario(args.scenario, args.settings)
    if args.episode is not None:
        from .campaign import episode_scenario

        sc = episode_scenario(args.from_dir, args.episode)
        return scenario_from_dict(apply_overrides(scenario_to_dict(sc), args.settings),
                                  source=f"{args.from_dir} episode {args.episode}")
    data = read_summary(args.from_dir)["scenario_data"]
    return scenario_from_dict(apply_overrides(data, args.settings), source=str(args.from_dir / "summary.json"))


def _cmd_run(args: argparse.Namespace) -> int:
    from .animation import default_animation_name
    from .io import RUN_FILES
    from .result import summary_line
    from .simulation import simulate

    scenario = _run_scenario(args)
    mode = args.mode or scenario.controller.mode
    if args.out is not None:
        out = args.out
    elif args.from_dir is not None:
        tail = "-rerun" if args.episode is None else f"-episode{args.episode}"
        out = args.from_dir.with_name(args.from_dir.name + tail)
    else:
        out = _out(args, scenario.name)
    if scenario.fleet:
        return _run_fleet(scenario, mode, args, check_output_dir(out, files=("fleet.json",)))
    out = check_output_dir(out, files=(*RUN_FILES, default_animation_name()) if args.animate else RUN_FILES)
    result = simulate(scenario, mode=mode, seed=args.seed, t_max=args.t_max)
    summary = result.save(out, plot=not args.no_plot)
    extra = ""
    if args.animate:
        extra = f", {result.animate(out / default_animation_name()).name}"
    print(f"{scenario.name} / {mode}: {summary_line(summary)} -> {out}{extra}")
    return 0


def _run_fleet(scenario: Any, mode: str, args: argparse.Namespace, out: Any) -> int:
    """``run`` on a scenario with a fleet: one folder per member and ``fleet.json``, one line per member."""
    from .fleet import simulate_fleet
    from .result import summary_line

    if args.animate:
        raise _UsageError("--animate is not available for a fleet (each member's folder has its figure)")
    fleet = simulate_fleet(scenario, mode=mode, seed=args.seed, t_max=args.t_max)
    summary = fleet.save(out, plot=not args.no_plot)
    width = max(len(n) for n in fleet.names)
    for name in fleet.names:
        print(f"{scenario.name} / {mode} / {name:<{width}}: {summary_line(summary['vessels'][name])}")
    pairs = ", ".join(f"{k} {v:.3f} m" for k, v in summary["min_separation"].items())
    print(f"{scenario.name} / {mode}: fleet safe={summary['safe']} reached_goal={summary['reached_goal']} "
          f"least separation {pairs} -> {out}")
    return 0


class _OneLine(logging.Handler):
    """``asv-safety: warning: message`` on stderr, written around any progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        message = " ".join(record.getMessage().split())
        tqdm.write(f"asv-safety: {record.levelname.lower()}: {message}", file=sys.stderr)


@contextlib.contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Route warnings through the ``asv_safety`` logger and show its records one line each."""
    logger = logging.getLogger("asv_safety")
    handler = _OneLine(logging.WARNING)
    logger.addHandler(handler)

    def show(message: Any, category: type[Warning], filename: str, lineno: int, file: Any = None,
             line: str | None = None) -> None:
        logger.warning("%s: %s", category.__name__, message)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FallbackWarning)  # every fallback is already a log record
            warnings.showwarning = show
            yield
    finally:
        logger.removeHandler(handler)


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """Ctrl-C stops the command even when it arrives inside a solver.

    CasADi's solvers catch an interrupt that lands inside them and carry on (IPOPT logs
    ``KeyboardInterruptException`` and returns its answer), so a Ctrl-C could be lost and a
    campaign run to its end. The handler therefore also watches the Python frame that called
    into the solver: when that frame returns, a profile hook raises ``KeyboardInterrupt`` at
    once, so the interrupt reaches Python code on the solver's return, whatever its share of
    the run time. As a second line, the main thread is interrupted again every 0.1 s until
    the command ends (for a solver that calls back into Python and swallows the interrupt there).
    """
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield  # a background job that ignores Ctrl-C keeps ignoring it
        return
    stop = threading.Event()
    outer_profile = sys.getprofile()

    def repeat() -> None:
        while not stop.wait(0.1):
            _thread.interrupt_main()

    repeater = threading.Thread(target=repeat, daemon=True)

    def watch(caller: Any) -> None:
        def on_return(frame: Any, event: str, arg: Any) -> None:
            # a hook set during a C call sees no "c_return" for it, but it sees its caller return;
            # a profile hook that raises is unset by the interpreter, so this fires once
            if event == "return" and frame is caller:
                raise KeyboardInterrupt

        sys.setprofile(on_return)

    def on_sigint(signum: int, frame: Any) -> None:
        if not repeater.is_alive() and not stop.is_set():
            repeater.start()
        if frame is not None:
            watch(frame)  # the frame that was running: a solver's caller, if it landed inside one
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        stop.set()
        sys.setprofile(outer_profile)
        if repeater.is_alive():
            repeater.join()
        signal.signal(signal.SIGINT, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``asv-safety`` and ``python -m asv_safety``."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
        _check_common(args)
        commands = {"run": _cmd_run, "compare": _cmd_compare, "bench": _cmd_bench, "campaign": _cmd_campaign}
        with _one_line_warnings(), _interruptible():
            return commands[args.command](args)
    except SystemExit as exc:  # --version and --help
        return int(exc.code or 0)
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
