"""Result files, written atomically: ``trajectory.csv``, ``steps.csv``, ``summary.json``, ``result.npz``.

- ``trajectory.csv``: one row per control instant, numbers only (empty cells where a value does not
  apply), so a reader that parses every cell as a float reads all of it. Its first 23 columns
  (:data:`CSV_COLUMNS`) never change; the step columns (:data:`STEP_COLUMNS`) and one barrier value
  per barrier (``h_obstacle[0]``, ..., ``h_border[1]``) follow them.
- ``steps.csv``: one row per control step, the step's words (:data:`STEPS_CSV_COLUMNS`): solver
  status, fallback rung, cause and detail, binding barrier.
- ``summary.json``: :meth:`Result.summary` plus the package version and the resolved
  scenario as data (``scenario_data``), from which ``asv-safety run --from DIR`` repeats the run.
- ``result.npz``: every array and step record exactly, for :meth:`Result.load`.

This module reads a :class:`~asv_safety.result.Result` and returns the fields to build one;
it never imports the class, so the result's own ``save``/``load`` can delegate here.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._files import atomic_write_text, irregular_kind, publish, read_text_file
from ._version import __version__
from .control import Fallback, FallbackCause, SolveStatus, StepInfo
from .errors import ConfigError
from .planning import Route
from .scenario import MODES, scenario_from_dict, scenario_to_dict

if TYPE_CHECKING:
    from .result import Result

__all__ = ["CSV_COLUMNS", "STEPS_CSV_COLUMNS", "STEP_COLUMNS", "atomic_write_text", "read_run", "read_steps_csv",
           "RUN_FILES", "read_summary", "read_trajectory_csv", "resolved_scenario_data", "run_table", "steps_table",
           "trajectory_table", "write_run", "write_steps_csv", "write_summary", "write_trajectory_csv"]

CSV_COLUMNS = (
    "t,x,y,psi,u,v,r,x_hat,y_hat,psi_hat,u_hat,v_hat,r_hat,wx_hat,wy_hat,wx,wy,gx,gy,f1,f2,f3,solve_ms"
).split(",")
"""The first 23 columns of ``trajectory.csv``: truth, estimate, flow, gust, thrust, step time (ms)."""

STEP_COLUMNS = ["clearance_obstacle", "clearance_border", "slack_max", "modified", "deadline_miss"]
"""Columns after :data:`CSV_COLUMNS`: least hull clearance (m) to an obstacle edge and to a bank, the
step's largest slack, the filter's change of the input (N, empty for modes without a nominal) and the
deadline miss (0/1). The barrier values follow."""

STEPS_CSV_COLUMNS = ["t", "status", "fallback", "fallback_cause", "fallback_detail", "binding"]
"""The columns of ``steps.csv``, one row per control step: its time (s), the optimizer's status, the
fallback rung, cause and detail (empty when none) and the binding barrier (empty when none)."""


def trajectory_table(result: Result) -> dict[str, np.ndarray]:
    """The columns of ``trajectory.csv``, in order, one row per instant (step values NaN on the last).

    Every column is a float array of length ``len(result.t)``.
    """
    n, K = len(result.t), result.steps
    clearance = np.asarray(result.clearance)

    def per_step(values: Any) -> np.ndarray:
        return np.concatenate([np.asarray(values, dtype=float).reshape(K), np.full(n - K, math.nan)])

    def least(mask: np.ndarray) -> np.ndarray:
        return clearance[:, mask].min(axis=1) if mask.any() else np.full(n, math.nan)

    infos = result.infos
    cols: dict[str, np.ndarray] = {"t": result.t}
    for block, names in ((result.x, CSV_COLUMNS[1:7]), (result.x_hat, CSV_COLUMNS[7:13]),
                         (result.w_hat, ["wx_hat", "wy_hat"]), (result.w, ["wx", "wy"]), (result.gust, ["gx", "gy"])):
        cols.update({name: block[:, j] for j, name in enumerate(names)})
    cols.update({f"f{j + 1}": per_step(result.F[:, j]) for j in range(3)})
    cols["solve_ms"] = per_step(result.solve_ms)
    cols["clearance_obstacle"] = least(result.is_obstacle)
    cols["clearance_border"] = least(~result.is_obstacle)
    cols["slack_max"] = per_step([i.slack_max for i in infos])
    cols["modified"] = per_step(result.modified)
    cols["deadline_miss"] = per_step([float(i.deadline_miss) for i in infos])
    cols.update({f"h_{name}": result.h[:, j] for j, name in enumerate(result.barrier_names)})
    return cols


def _step_words(infos: Sequence[StepInfo]) -> dict[str, np.ndarray]:
    """The word-valued step records under their ``steps.csv`` names (``""`` where there is none)."""
    def words(values: Iterable[str]) -> np.ndarray:
        return np.array(list(values), dtype=str)

    return {"status": words(i.status.value for i in infos),
            "fallback": words(i.fallback.rung if i.fallback else "" for i in infos),
            "fallback_cause": words(i.fallback.cause.value if i.fallback else "" for i in infos),
            "fallback_detail": words(i.fallback.detail if i.fallback else "" for i in infos),
            "binding": words("" if i.binding is None else i.binding for i in infos)}


def steps_table(result: Result) -> dict[str, np.ndarray]:
    """The columns of ``steps.csv`` (:data:`STEPS_CSV_COLUMNS`), one row per control step ``k = 0..K-1``:
    ``t`` as floats, the rest as string arrays.
    """
    return {"t": np.asarray(result.t[: result.steps], dtype=float), **_step_words(result.infos)}


def run_table(result: Result) -> dict[str, np.ndarray]:
    """:func:`trajectory_table` with the words of :func:`steps_table` beside it, one row per instant
    (the words empty on the last row); what :meth:`Result.to_dataframe` shows.
    """
    cols = trajectory_table(result)
    pad = len(result.t) - result.steps
    for name, words in _step_words(result.infos).items():
        cols[name] = np.concatenate([words, np.full(pad, "", dtype=words.dtype)])
    return cols


def _cell(v: Any) -> str:
    if isinstance(v, str):
        return v
    f = float(v)
    return "" if math.isnan(f) else repr(f)


def _write_csv(table: dict[str, np.ndarray], rows: int, path: str | Path) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(table))
    columns = list(table.values())
    for k in range(rows):
        writer.writerow([_cell(c[k]) for c in columns])
    atomic_write_text(path, buf.getvalue())


def write_trajectory_csv(result: Result, path: str | Path) -> None:
    """One row per control instant (see :func:`trajectory_table`), numbers at full precision (``repr``),
    empty cells where a value does not apply.
    """
    _write_csv(trajectory_table(result), len(result.t), path)


def write_traffic_csv(result: Result, path: str | Path) -> None:
    """``t,name,x,y,psi,clearance``: every traffic vessel at every control instant (its motion as the
    scenario defines it) and our hull circle's clearance to its hull circle (m).
    """
    P, c = result.traffic_poses(), result.traffic_clearance
    names = [tv.name for tv in result.scenario.traffic]
    n = len(names)
    table = {"t": np.repeat(result.t, n), "name": np.array(names * len(result.t), dtype=object),
             "x": P[:, :, 0].ravel(), "y": P[:, :, 1].ravel(), "psi": P[:, :, 2].ravel(), "clearance": c.ravel()}
    _write_csv(table, n * len(result.t), path)


def write_steps_csv(result: Result, path: str | Path) -> None:
    """One row per control step (see :func:`steps_table`), ``t`` at full precision, empty words for none."""
    _write_csv(steps_table(result), result.steps, path)


def _read_csv(path: str | Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ConfigError(f"{str(path)!r} is empty (no header)")
    return rows[0], rows[1:]


def _floats(path: str | Path, name: str, cells: list[str]) -> np.ndarray:
    try:
        return np.array([float(c) if c != "" else math.nan for c in cells], dtype=float)
    except ValueError as exc:
        raise ConfigError(f"{str(path)!r}: column {name!r} is not numeric: {exc}") from exc


def read_trajectory_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a ``trajectory.csv`` as float arrays (empty cells become NaN).

    Raises
    ------
    ConfigError
        If the file is empty or a cell is not a number.
    """
    header, body = _read_csv(path)
    return {name: _floats(path, name, [r[i] for r in body]) for i, name in enumerate(header)}


def read_steps_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a ``steps.csv``: ``t`` as floats, the words as string arrays (``""`` for none).

    Raises
    ------
    ConfigError
        If the file is empty or a time is not a number.
    """
    header, body = _read_csv(path)
    return {name: (_floats(path, name, [r[i] for r in body]) if name == "t"
                   else np.array([r[i] for r in body], dtype=str)) for i, name in enumerate(header)}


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


def read_summary(directory: str | Path) -> dict[str, Any]:
    """The ``summary.json`` of a run folder.

    Raises
    ------
    ConfigError
        If it cannot be read or is not a run's summary.
    """
    path = Path(directory) / "summary.json"
    text = read_text_file(path, "the run summary", SUMMARY_LIMIT)  # a FIFO or a directory: one line, no hang
    try:
        summary = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"cannot read the run summary {str(path)!r}: {exc}") from None
    if not isinstance(summary, dict) or "scenario_data" not in summary:
        raise ConfigError(f"{path} holds no scenario_data (written by an older version?)")
    if not isinstance(summary["scenario_data"], dict):
        raise ConfigError(f"{path}: scenario_data must be a table, got {type(summary['scenario_data']).__name__}",
                          field="scenario_data")
    return summary


def resolved_scenario_data(result: Result) -> dict[str, Any]:
    """The run's scenario as data, with the mode, seed and time limit it actually ran with.

    A waterway read from a GeoJSON file is written as the polygon and holes it gave (the origin
    subtracted), so the data repeats the run without the file, and unchanged if it is edited.
    """
    data = scenario_to_dict(result.scenario)
    water = result.scenario.waterway
    if water is not None and water.geojson is not None:
        data["waterway"] = {"polygon": [list(p) for p in water.exterior],
                            "holes": [[list(p) for p in ring] for ring in water.interiors]}
    data["simulation"].update(seed=int(result.seed), t_max=float(result.t_max or data["simulation"]["t_max"]))
    if result.mode in MODES:
        data["controller"]["mode"] = result.mode
    return data


_ARRAYS = ("t", "x", "x_hat", "w_hat", "w", "gust", "F", "solve_ms")
SUMMARY_LIMIT = 1 << 26
"""Largest ``summary.json`` read back (bytes): its scenario may hold a waterway of many points."""
RUN_FILES = ("summary.json", "trajectory.csv", "steps.csv", "result.npz", "trajectory.png")
"""The files :func:`write_run` writes into a run's folder."""


def _padded(arrays: list[np.ndarray | None], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Plans of varying length (or none) as one NaN-padded array and the lengths."""
    lengths = np.array([-1 if a is None else len(a) for a in arrays], dtype=int)
    rows = max([len(a) for a in arrays if a is not None], default=0)
    out = np.full((len(arrays), rows, width), math.nan)
    for k, a in enumerate(arrays):
        if a is not None:
            out[k, : len(a)] = a
    return out, lengths


def _step_arrays(result: Result) -> dict[str, np.ndarray]:
    infos = result.infos
    plan_u, plan_u_len = _padded([i.plan_u for i in infos], 3)
    plan_x, plan_x_len = _padded([i.plan_x for i in infos], 6)
    nominal = np.array([np.asarray(i.extras.get("nominal_u", [math.nan] * 3), dtype=float) for i in infos])
    words = _step_words(infos)
    return {
        "status": words["status"],
        "step_time": np.array([i.step_time for i in infos]),
        "binding": words["binding"],
        "binding_value": np.array([i.binding_value for i in infos]),
        "slack_max": np.array([i.slack_max for i in infos]),
        "deadline_miss": np.array([i.deadline_miss for i in infos], dtype=bool),
        "fallback_rung": words["fallback"],
        "fallback_cause": words["fallback_cause"],
        "fallback_detail": words["fallback_detail"],
        "plan_u": plan_u, "plan_u_len": plan_u_len, "plan_x": plan_x, "plan_x_len": plan_x_len,
        "nominal_u": nominal.reshape(len(infos), 3),
    }


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        publish(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def write_run(result: Result, out_dir: str | Path, plot: bool = True) -> dict[str, Any]:
    """Write ``summary.json``, ``trajectory.csv``, ``steps.csv``, ``result.npz``, ``trajectory.png``
    and, with traffic, ``traffic.csv`` into ``out_dir``.

    Returns
    -------
    dict
        The summary as written (with ``version`` and ``scenario_data``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = {**result.summary(), "version": __version__, "scenario_data": resolved_scenario_data(result)}
    write_trajectory_csv(result, out / "trajectory.csv")
    write_steps_csv(result, out / "steps.csv")
    if result.scenario.traffic:
        write_traffic_csv(result, out / "traffic.csv")
    arrays = {name: np.asarray(getattr(result, name)) for name in _ARRAYS}
    if result.P is not None:
        arrays["P"] = result.P
    if result.route is not None:
        arrays["route"] = result.route.waypoints
    arrays.update({f"replanned_{i}": r.waypoints for i, r in enumerate(result.replanned)})
    _write_npz(out / "result.npz", {**arrays, **_step_arrays(result)})
    if plot:
        from .plotting import plot_trajectory

        plot_trajectory(result, out / "trajectory.png")
    write_summary(summary, out / "summary.json")
    return summary


def _infos(z: Any) -> list[StepInfo]:
    out = []
    for k in range(len(z["status"])):
        rung = str(z["fallback_rung"][k])
        fallback = (Fallback(rung, FallbackCause(str(z["fallback_cause"][k])), str(z["fallback_detail"][k]))
                    if rung else None)
        nu, nx = int(z["plan_u_len"][k]), int(z["plan_x_len"][k])
        nominal = z["nominal_u"][k]
        out.append(StepInfo(
            status=SolveStatus(str(z["status"][k])), step_time=float(z["step_time"][k]),
            binding=str(z["binding"][k]) or None, binding_value=float(z["binding_value"][k]),
            slack_max=float(z["slack_max"][k]), fallback=fallback, deadline_miss=bool(z["deadline_miss"][k]),
            plan_u=None if nu < 0 else z["plan_u"][k, :nu].copy(),
            plan_x=None if nx < 0 else z["plan_x"][k, :nx].copy(),
            extras={} if np.all(np.isnan(nominal)) else {"nominal_u": nominal.copy()}))
    return out


def read_run(directory: str | Path) -> dict[str, Any]:
    """The fields of the :class:`~asv_safety.result.Result` saved in ``directory`` (``summary.json`` and
    ``result.npz``). Step records keep status, timing, binding, slack, fallback, plans and the nominal
    input; other per-mode diagnostics are not saved.

    Raises
    ------
    ConfigError
        If a file is missing or unreadable.
    """
    d = Path(directory)
    summary = read_summary(d)
    scenario = scenario_from_dict(summary["scenario_data"], source=str(d / "summary.json"))
    if (kind := irregular_kind(d / "result.npz")) is not None:
        raise ConfigError(f"cannot read {str(d / 'result.npz')!r}: it is {kind}, not a regular file")
    try:
        with np.load(d / "result.npz", allow_pickle=False) as z:
            arrays = {name: z[name] for name in _ARRAYS}
            P = z["P"] if "P" in z.files else None
            route = Route(z["route"]) if "route" in z.files else None
            n_replanned = sum(f.startswith("replanned_") for f in z.files)
            replanned = tuple(Route(z[f"replanned_{i}"]) for i in range(n_replanned))
            infos = _infos(z)
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"cannot read {str(d / 'result.npz')!r}: {exc}") from exc
    barriers = scenario.barrier_set()
    x = arrays["x"]
    return {**arrays, "scenario": scenario, "mode": summary["mode"], "seed": int(summary["seed"]),
            "dt": scenario.controller.dt, "infos": infos, "route": route, "h": barriers.values(x[:, :2], x[:, 2]),
            "barrier_names": barriers.names, "is_obstacle": barriers.is_obstacle,
            "reached_goal": bool(summary["reached_goal"]), "time_to_goal": summary["time_to_goal"],
            "build_s": float(summary["build_s"]), "P": P, "clearance": barriers.clearances(x[:, :2], x[:, 2]),
            "t_max": summary.get("t_max"), "replanned": replanned,
            "label": "" if summary.get("label") == summary["mode"] else summary["label"]}
