"""Result files: ``trajectory.csv`` and ``summary.json``, written atomically."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write_text
from .simulation import Result

__all__ = ["CSV_COLUMNS", "atomic_write_text", "write_trajectory_csv", "read_trajectory_csv", "write_summary",
           "write_run"]

CSV_COLUMNS = (
    "t,x,y,psi,u,v,r,x_hat,y_hat,psi_hat,u_hat,v_hat,r_hat,wx_hat,wy_hat,wx,wy,gx,gy,f1,f2,f3,solve_ms"
).split(",")
"""Header of ``trajectory.csv``: truth, estimate, flow, gust, thrust, step time (ms)."""


def _cell(v: float) -> str:
    return repr(float(v))


def write_trajectory_csv(result: Result, path: str | Path) -> None:
    """One row per control instant; thrust and solve time empty on the last row."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    n = len(result.t)
    for k in range(n):
        row = [result.t[k], *result.x[k], *result.x_hat[k], *result.w_hat[k], *result.w[k], *result.gust[k]]
        cells = [_cell(v) for v in row]
        if k < result.steps:
            cells += [_cell(v) for v in result.F[k]] + [_cell(result.solve_ms[k])]
        else:
            cells += ["", "", "", ""]
        writer.writerow(cells)
    atomic_write_text(path, buf.getvalue())


def read_trajectory_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a ``trajectory.csv`` as float arrays (empty cells become NaN)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    data = np.array([[float(c) if c != "" else math.nan for c in r] for r in body]).reshape(len(body), len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_summary(summary: dict[str, Any], path: str | Path) -> None:
    """``summary.json`` (non-finite floats become ``null``)."""
    atomic_write_text(path, json.dumps(_jsonable(summary), indent=2, sort_keys=False) + "\n")


def write_run(result: Result, out_dir: str | Path, plot: bool = True) -> dict[str, Any]:
    """Write ``summary.json``, ``trajectory.csv`` and ``trajectory.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    write_trajectory_csv(result, out / "trajectory.csv")
    if plot:
        from .plotting import plot_trajectory

        plot_trajectory(result, out / "trajectory.png")
    write_summary(summary, out / "summary.json")
    return summary
