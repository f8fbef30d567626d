"""Side-by-side comparison of controller modes (and variants of them) on one scenario and seed.

A run of the comparison is a mode, optionally with settings of its own: ``"mpc-cbf"``, or
``"mpc-cbf:controller.flow_model=none"`` (the same mode predicting without the flow). Runs
are independent and may go to parallel worker processes (``jobs``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._files import atomic_write_text
from ._parallel import call_in_worker, replay
from .errors import ConfigError
from .io import write_run
from .result import STALL_WINDOW, Result
from .scenario import MODES, Scenario, apply_overrides, scenario_from_dict, scenario_to_dict
from .simulation import simulate

__all__ = ["COMPARISON_COLUMNS", "COMPARISON_FILES", "Variant", "compare", "comparison_row", "format_cell",
           "parse_variant", "run_folder", "write_comparison"]

COMPARISON_FILES = ("comparison.csv", "comparison.md", "trajectories.png", "speed_thrust.png")
"""The files :func:`write_comparison` writes beside the runs' folders."""

COMPARISON_COLUMNS = [
    "mode", "outcome", "safe", "reached_goal", "stalled", "fallbacks", "slack_steps", "min_clearance_obstacle",
    "min_clearance_border", "min_h_obstacle", "min_h_border", "time_to_goal", "path_length", "control_effort",
    "input_roughness", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "slack_max",
]
"""Columns of ``comparison.csv``: clearances in metres (hull to obstacle edge, hull to bank), control
effort ``sum |F|^2 dt``, roughness ``sum |F_k+1 - F_k|^2``. ``mode`` holds the run's label."""


@dataclass(frozen=True)
class Variant:
    """One run of a comparison: a mode and settings applied to the scenario for it.

    Attributes
    ----------
    mode : str
    settings : tuple of str
        ``"TABLE.KEY=VALUE"`` settings (see :func:`asv_safety.scenario.apply_overrides`).
    label : str
        Its name in tables, legends and folder names (default: the text it was parsed from).
    """

    mode: str
    settings: tuple[str, ...] = ()
    label: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"unknown mode {self.mode!r} (choose from {', '.join(MODES)})", field="mode")
        if not self.label:
            object.__setattr__(self, "label", ":".join((self.mode, *self.settings)))

    def scenario(self, base: Scenario) -> Scenario:
        """``base`` with this variant's settings (validated like a file)."""
        if not self.settings:
            return base
        return scenario_from_dict(apply_overrides(scenario_to_dict(base), self.settings), source=self.label)


def run_folder(label: str) -> str:
    """The folder of a run in a comparison: its label with anything but letters, digits, ``.-_`` as ``_``."""
    return re.sub(r"[^\w.-]+", "_", label)


def parse_variant(text: str | Variant) -> Variant:
    """``"MODE"`` or ``"MODE:TABLE.KEY=VALUE[:TABLE.KEY=VALUE...]"`` as a :class:`Variant`."""
    if isinstance(text, Variant):
        return text
    mode, *settings = (part.strip() for part in str(text).split(":"))
    return Variant(mode, tuple(settings), str(text).strip())


def comparison_row(result: Result) -> dict[str, Any]:
    """One run's row of the comparison table."""
    s = result.summary()
    return {k: (result.name if k == "mode" else s[k]) for k in COMPARISON_COLUMNS}


def _run(base: Scenario, variant: Variant, seed: int | None, t_max: float | None, parent_pid: int
         ) -> tuple[Result, list[str]]:
    def one() -> Result:
        result = simulate(variant.scenario(base), mode=variant.mode, seed=seed, t_max=t_max)
        return result if variant.label == variant.mode else dataclasses.replace(result, label=variant.label)

    return call_in_worker(parent_pid, one)


def compare(scenario: Scenario, modes: Sequence[str | Variant], seed: int | None = None,
            out_dir: str | Path | None = None, t_max: float | None = None, plot: bool = True, *, jobs: int = 1,
            progress: bool = False) -> list[Result]:
    """Run every mode (or variant) on the same scenario and seed; optionally write everything into ``out_dir``.

    Writes ``<out>/<run>/`` (as ``asv-safety run``), ``comparison.csv``, ``comparison.md``,
    ``trajectories.png`` (overlay, zoom on the tightest passage, clearance over time) and
    ``speed_thrust.png``.

    Parameters
    ----------
    jobs : int
        Worker processes (joblib); 1 runs here, one after another.
    progress : bool
        Show a progress bar (stderr).

    Returns
    -------
    list of Result
        In the order of ``modes``.
    """
    from joblib import Parallel, delayed

    variants = [parse_variant(m) for m in modes]
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"compare: every run needs its own name, got {labels}")
    if jobs < 1:
        raise ConfigError(f"compare: jobs must be >= 1, got {jobs}")
    for v in variants:
        v.scenario(scenario)  # a bad setting fails here, before any run
    pid = os.getpid()
    bar = _bar(len(variants), progress)
    done: dict[str, Result] = {}
    runs = Parallel(n_jobs=min(jobs, len(variants)), return_as="generator_unordered")(
        delayed(_run)(scenario, v, seed, t_max, pid) for v in variants)
    for result, messages in runs:
        replay(messages, prefix=f"{result.name}: " if messages else "")
        done[result.name] = result
        bar(result)
    results = [done[label] for label in labels]
    if out_dir is not None:
        write_comparison(results, out_dir, plot=plot)
    return results


def _bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return lambda result: None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="run", desc="compare", leave=True)

    def update(result: Result) -> None:
        bar.set_postfix_str(f"{result.name}: {result.outcome}", refresh=False)
        bar.update(1)
        if bar.n >= total:
            bar.close()

    return update


def format_cell(v: Any, spec: str = ".4g", *, bad: bool = False) -> str:
    """A table cell: ``—`` for missing, yes / no for booleans (the ``bad`` one in bold), floats with ``spec``."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        word = "yes" if v else "no"
        return f"**{word}**" if v == bad else word
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def write_comparison(results: Sequence[Result], out_dir: str | Path, plot: bool = True) -> list[dict[str, Any]]:
    """Write each run, the comparison table (csv and markdown) and the figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in results:
        write_run(r, out / run_folder(r.name), plot=plot)
        rows.append(comparison_row(r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COMPARISON_COLUMNS, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(out / "comparison.csv", buf.getvalue())
    md = ["| " + " | ".join(COMPARISON_COLUMNS) + " |", "|" + "---|" * len(COMPARISON_COLUMNS)]
    md += ["| " + " | ".join(format_cell(row[k], bad=k == "stalled") for k in COMPARISON_COLUMNS) + " |"
           for row in rows]
    sc = results[0].scenario
    head = (f"# Comparison on `{sc.name}` (seed {results[0].seed})\n\n"
            "Clearances are in metres: hull to the obstacle's edge, hull to the bank. `min_h_*` are the "
            "barrier values (dimensionless for obstacles, metres for banks). A run is a `success` only when "
            f"it is safe and reaches the goal; `stalled` means no progress over the last {STALL_WINDOW:g} s "
            "(over the whole run when it is shorter).\n\n")
    atomic_write_text(out / "comparison.md", head + "\n".join(md) + "\n")
    if plot:
        from .plotting import plot_comparison, plot_speed_thrust

        plot_comparison(results, out / "trajectories.png")
        plot_speed_thrust(results, out / "speed_thrust.png")
    return rows
