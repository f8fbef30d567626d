"""Side-by-side comparison of controller modes on one scenario and seed."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._files import atomic_write_text
from .io import write_run
from .scenario import Scenario
from .simulation import Result, simulate

__all__ = ["COMPARISON_COLUMNS", "comparison_row", "compare", "format_cell", "write_comparison"]

COMPARISON_COLUMNS = [
    "mode", "safe", "min_h_obstacle", "min_h_border", "reached_goal", "time_to_goal", "path_length",
    "control_effort", "input_roughness", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "slack_steps",
    "slack_max", "fallbacks",
]
"""Columns of ``comparison.csv``: control effort is ``sum |F|^2 dt``, roughness ``sum |F_k+1 - F_k|^2``."""


def comparison_row(result: Result) -> dict[str, Any]:
    """One mode's row of the comparison table."""
    s = result.summary()
    return {k: s[k] for k in COMPARISON_COLUMNS}


def compare(scenario: Scenario, modes: Sequence[str], seed: int | None = None, out_dir: str | Path | None = None,
            t_max: float | None = None, plot: bool = True) -> list[Result]:
    """Run every mode on the same scenario and seed; optionally write everything into ``out_dir``.

    Writes ``<out>/<mode>/`` (as ``asv-safety run``), ``comparison.csv``, ``comparison.md``,
    ``trajectories.png`` (overlay with a zoomed inset on the tightest passage) and
    ``speed_thrust.png``.
    """
    results = [simulate(scenario, mode=m, seed=seed, t_max=t_max) for m in modes]
    if out_dir is not None:
        write_comparison(results, out_dir, plot=plot)
    return results


def format_cell(v: Any, spec: str = ".4g") -> str:
    """A table cell: ``—`` for missing, yes / **no** for booleans, floats with ``spec``."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def write_comparison(results: Sequence[Result], out_dir: str | Path, plot: bool = True) -> list[dict[str, Any]]:
    """Write each run, the comparison table (csv and markdown) and the figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in results:
        write_run(r, out / r.mode, plot=plot)
        rows.append(comparison_row(r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COMPARISON_COLUMNS, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(out / "comparison.csv", buf.getvalue())
    md = ["| " + " | ".join(COMPARISON_COLUMNS) + " |", "|" + "---|" * len(COMPARISON_COLUMNS)]
    md += ["| " + " | ".join(format_cell(row[k]) for k in COMPARISON_COLUMNS) + " |" for row in rows]
    sc = results[0].scenario
    head = f"# Comparison on `{sc.name}` (seed {results[0].seed})\n\n"
    atomic_write_text(out / "comparison.md", head + "\n".join(md) + "\n")
    if plot:
        from .plotting import plot_comparison, plot_speed_thrust

        plot_comparison(results, out / "trajectories.png")
        plot_speed_thrust(results, out / "speed_thrust.png")
    return rows
