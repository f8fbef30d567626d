"""A closed-loop run: its arrays, its metrics, and the one-line verdict.

:class:`Result` is what :func:`~asv_safety.simulation.simulate` returns. It keeps
what files, figures and tables need (barrier names, which barriers are obstacles,
the control period) instead of rebuilding it from the scenario, and offers the
usual conveniences, each delegated to the module that owns it: ``to_dataframe``
and ``save``/``load`` (:mod:`asv_safety.io`), ``plot`` (:mod:`asv_safety.plotting`),
``animate`` (:mod:`asv_safety.animation`).

The verdict of a run (:attr:`Result.outcome`) is one word:

- ``success``: every barrier held on the true trajectory and the goal was reached;
- ``unsafe``: some barrier was violated (whatever else happened);
- ``stalled``: safe, but no progress over the last :data:`STALL_WINDOW` seconds (over the whole
  run, at the same rate, when it is shorter);
- ``timeout``: safe and still moving, but the goal was not reached within ``t_max``.

A run that never leaves its start is therefore never a plain success.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .control import StepInfo
from .hull import vessel_hull
from .planning import Route
from .traffic import traffic_clearances, traffic_poses

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .scenario import Scenario

__all__ = ["FALLBACK_RECORDS_KEPT", "MODIFIED_TOL", "OUTCOMES", "STALL_PROGRESS", "STALL_WINDOW", "Result",
           "summary_line", "summary_title"]

FALLBACK_RECORDS_KEPT = 50
"""At most this many individual fallback records go into ``summary.json`` (all are counted)."""

STALL_WINDOW = 20.0
"""A run that has not reached its goal is *stalled* when, over its last ``STALL_WINDOW`` seconds, ..."""
STALL_PROGRESS = 0.25
"""... the vessel progressed less than this (m) along its route (towards the goal without a route);
a run shorter than the window is judged over its whole length, against the same rate."""

MODIFIED_TOL = 0.01
"""A step's input counts as *modified* by the filter when it differs from the nominal by more than this (N)."""

OUTCOMES = ("success", "unsafe", "stalled", "timeout")
"""The words of :attr:`Result.outcome`."""


@dataclass
class Result:
    """A closed-loop run.

    Arrays have one row per control instant ``k = 0..K`` (``K`` steps taken);
    ``F``, ``solve_ms`` and ``infos`` have ``K`` rows.
    """

    scenario: Scenario
    mode: str
    seed: int
    dt: float
    t: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    w_hat: np.ndarray
    w: np.ndarray
    gust: np.ndarray
    F: np.ndarray
    solve_ms: np.ndarray
    """Wall time of each whole control step (ms)."""
    infos: list[StepInfo]
    route: Route | None
    h: np.ndarray
    """Barrier values along the true trajectory, shape (K+1, n_b)."""
    barrier_names: list[str]
    is_obstacle: np.ndarray
    """Which columns of ``h`` are obstacles (the rest are borders)."""
    reached_goal: bool
    time_to_goal: float | None
    build_s: float = 0.0
    P: np.ndarray | None = None
    """Estimate covariances of ``[x, w]`` at each instant, shape (K+1, 8, 8); ``None`` without estimator."""
    clearance: np.ndarray | None = None
    """Hull-to-barrier distances (m) along the true trajectory, shape (K+1, n_b); computed when not given."""
    t_max: float | None = None
    """The simulated time limit of the run (s); the scenario's when not given."""
    label: str = ""
    """A name for the run in tables and legends (the mode when empty)."""
    replanned: tuple[Route, ...] = ()
    """The routes the reference planned again during the run, in order (traffic that will not move, a stall)."""

    def __post_init__(self) -> None:
        if self.clearance is None:
            self.clearance = self.scenario.barrier_set().clearances(self.x[:, :2], self.x[:, 2])
        if self.t_max is None:
            self.t_max = self.scenario.simulation.t_max

    def __repr__(self) -> str:
        s = self.summary()
        return (f"Result({self.scenario.name!r}, mode={self.mode!r}, seed={self.seed}, steps={self.steps}, "
                f"outcome={s['outcome']!r}, time_to_goal={s['time_to_goal']}, fallbacks={s['fallbacks']}, "
                f"min_clearance={_round(_min(self.clearance))} m)")

    # -- metrics ------------------------------------------------------------------------
    @property
    def name(self) -> str:
        """The run's label, or its mode."""
        return self.label or self.mode

    @property
    def steps(self) -> int:
        """Control steps taken."""
        return len(self.F)

    @property
    def safe(self) -> bool:
        """Every barrier ``h >= 0`` at every sample of the true trajectory, every traffic vessel's included."""
        return bool((self.h.size == 0 or np.min(self.h) >= 0.0) and np.all(self.traffic_h >= 0.0))

    @cached_property
    def _poses(self) -> np.ndarray:
        return np.array([traffic_poses(self.scenario.traffic, tk) for tk in self.t]).reshape(
            len(self.t), len(self.scenario.traffic), 5)

    @cached_property
    def _traffic(self) -> tuple[np.ndarray, np.ndarray]:
        return traffic_clearances(self.scenario.traffic, self._poses, self.x[:, :2],
                                  self.scenario.vessel.hull_radius, vessel_hull(self.scenario.vessel), self.x[:, 2])

    @property
    def traffic_h(self) -> np.ndarray:
        """The moving barrier of every traffic vessel along the true trajectory, shape (K+1, n_traffic)."""
        return self._traffic[0]

    @property
    def traffic_clearance(self) -> np.ndarray:
        """Our hull to each traffic vessel's rectangle (m), the better of our two covers, shape (K+1, n_traffic)."""
        return self._traffic[1]

    def traffic_poses(self) -> np.ndarray:
        """Every traffic vessel's ``(x, y, psi, vx, vy)`` at every instant, shape (K+1, n_traffic, 5)."""
        return self._poses

    def progress(self, k0: int, k1: int) -> float:
        """Progress (m) from instant ``k0`` to ``k1``: along the route, or towards the goal without one."""
        a, b = self.x[k0, :2], self.x[k1, :2]
        if self.route is not None:
            return float(self.route.project(b) - self.route.project(a))
        goal = self.scenario.x_goal[:2]
        return float(np.linalg.norm(a - goal) - np.linalg.norm(b - goal))

    @property
    def stall_window(self) -> float:
        """The time (s) :attr:`stalled` judges: the last :data:`STALL_WINDOW` s, or the whole run when shorter."""
        return float(min(STALL_WINDOW, self.t[-1] - self.t[0]))

    @property
    def stalled(self) -> bool:
        """The goal was not reached and the last :attr:`stall_window` s brought less progress than
        :data:`STALL_PROGRESS` m per :data:`STALL_WINDOW` s (a shorter run is held to the same rate,
        so that one that never moved is never reported as merely out of time).
        """
        window = self.stall_window
        if self.reached_goal or window <= 0.0:
            return False
        k0 = int(np.searchsorted(self.t, self.t[-1] - window - 1e-9))
        return self.progress(k0, len(self.t) - 1) < STALL_PROGRESS * window / STALL_WINDOW

    @property
    def outcome(self) -> str:
        """``success``, ``unsafe``, ``stalled`` or ``timeout`` (see the module docstring)."""
        if not self.safe:
            return "unsafe"
        if self.reached_goal:
            return "success"
        return "stalled" if self.stalled else "timeout"

    @property
    def modified(self) -> np.ndarray:
        """``max |F_k - F_nominal,k|`` (N) for each step; ``nan`` for modes without a nominal input."""
        out = np.full(self.steps, np.nan)
        for k, info in enumerate(self.infos):
            nominal = info.extras.get("nominal_u")
            if nominal is not None:
                out[k] = float(np.max(np.abs(self.F[k] - np.asarray(nominal, dtype=float))))
        return out

    def step_flags(self) -> dict[str, np.ndarray]:
        """Boolean masks over the steps: the filter ``modified`` the input (by more than
        :data:`MODIFIED_TOL`), a constraint ``slack`` was used, a ``fallback`` was applied.
        """
        return {"modified": np.nan_to_num(self.modified, nan=0.0) > MODIFIED_TOL,
                "slack": np.array([i.slack_max > 1e-6 for i in self.infos], dtype=bool),
                "fallback": np.array([i.fallback is not None for i in self.infos], dtype=bool)}

    def summary(self) -> dict[str, Any]:
        """The metrics of ``summary.json``."""
        clearance = np.zeros_like(self.h) if self.clearance is None else self.clearance  # set in __post_init__
        obst, bord = self.h[:, self.is_obstacle], self.h[:, ~self.is_obstacle]
        solve = self.solve_ms
        slack = np.array([i.slack_max for i in self.infos]) if self.infos else np.zeros(0)
        flags = self.step_flags()
        records = [(k, i.fallback) for k, i in enumerate(self.infos) if i.fallback is not None]
        path = float(np.sum(np.linalg.norm(np.diff(self.x[:, :2], axis=0), axis=1)))
        return {
            "scenario": self.scenario.name,
            "mode": self.mode,
            "label": self.name,
            "seed": self.seed,
            "outcome": self.outcome,
            "reached_goal": self.reached_goal,
            "time_to_goal": self.time_to_goal,
            "safe": self.safe,
            "stalled": self.stalled,
            "stall_window": self.stall_window,
            "min_clearance_obstacle": _min(clearance[:, self.is_obstacle]),
            "min_clearance_border": _min(clearance[:, ~self.is_obstacle]),
            "min_h_obstacle": _min(obst),
            "min_h_border": _min(bord),
            "min_clearance_traffic": _min(self.traffic_clearance),
            "min_h_traffic": _min(self.traffic_h),
            "clearance_traffic": {tv.name: float(np.min(self.traffic_clearance[:, j]))
                                  for j, tv in enumerate(self.scenario.traffic)},
            "steps": self.steps,
            "t_final": float(self.t[-1]),
            "t_max": self.t_max,
            "solve_ms_median": float(np.median(solve)) if solve.size else None,
            "solve_ms_p95": float(np.percentile(solve, 95)) if solve.size else None,
            "solve_ms_max": float(np.max(solve)) if solve.size else None,
            "slack_max": float(np.max(slack, initial=0.0)),
            "slack_steps": int(np.sum(flags["slack"])),
            "modified_steps": None if np.all(np.isnan(self.modified)) else int(np.sum(flags["modified"])),
            "fallbacks": len(records),
            "fallback_kinds": dict(Counter(f.rung for _, f in records)),
            "fallback_causes": dict(Counter(f.cause.value for _, f in records)),
            "fallback_records": [{"step": k, "t": float(self.t[k]), **f.as_dict()}
                                 for k, f in records[:FALLBACK_RECORDS_KEPT]],
            "deadline": self.scenario.controller.deadline,
            "deadline_misses": int(sum(i.deadline_miss for i in self.infos)),
            "statuses": dict(Counter(i.status.value for i in self.infos)),
            "path_length": path,
            "route_length": self.route.length if self.route is not None else None,
            "replans": len(self.replanned),
            "control_effort": float(np.sum(self.F**2) * self.dt),
            "input_roughness": float(np.sum(np.diff(self.F, axis=0) ** 2)) if len(self.F) > 1 else 0.0,
            "build_s": self.build_s,
        }

    def headline(self) -> str:
        """The run in one line (what ``asv-safety run`` prints): see :func:`summary_line`."""
        return summary_line(self.summary())

    def title(self) -> str:
        """The run as a figure title: see :func:`summary_title`."""
        return summary_title(self.summary())

    # -- conveniences, each delegated to the module that owns it ----------------------------
    def to_dataframe(self) -> Any:
        """One row per control instant (a ``pandas.DataFrame``): the columns of ``trajectory.csv``, then the
        step words of ``steps.csv`` (``status``, ``fallback``, ...; empty on the last row).
        """
        import pandas as pd

        from .io import run_table

        return pd.DataFrame(run_table(self))

    def save(self, directory: str | Path, plot: bool = True) -> dict[str, Any]:
        """Write the run into ``directory`` (see :func:`asv_safety.io.write_run`); its ``summary.json``."""
        from .io import write_run

        return write_run(self, directory, plot=plot)

    @classmethod
    def load(cls, directory: str | Path) -> Result:
        """A run saved by :meth:`save` (or ``asv-safety run``), arrays and step records exact."""
        from .io import read_run

        return cls(**read_run(directory))

    def plot(self, path: str | Path | None = None) -> Figure:
        """The trajectory figure (``trajectory.png``); saved when ``path`` is given."""
        from .plotting import plot_trajectory

        return plot_trajectory(self, path)

    def animate(self, path: str | Path, **options: Any) -> Path:
        """A GIF or MP4 of the run (see :func:`asv_safety.animation.animate`); the file written."""
        from .animation import animate

        return animate(self, path, **options)


def _min(a: np.ndarray | None) -> float | None:
    return float(np.min(a)) if a is not None and a.size else None


def _round(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(v, nd)


def _fmt(v: Any, spec: str, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return str(v) if isinstance(v, bool) else format(v, spec) + unit


def summary_line(s: dict[str, Any]) -> str:
    """A summary in one line: the outcome first, then ``key=value`` pairs (``-`` where one does not apply).

    Clearances are hull-to-obstacle-edge and hull-to-bank distances in metres; ``min_h_*``
    are the barrier values themselves (dimensionless for obstacles, metres for borders).
    """
    word = s["outcome"] if s["outcome"] == "success" else s["outcome"].upper()
    c_t = s.get("min_clearance_traffic")
    traffic = "" if c_t is None else f"clearance_traffic={_fmt(c_t, '.3f', 'm')} "
    return (f"{word} safe={s['safe']} reached_goal={s['reached_goal']} stalled={s['stalled']} "
            f"fallbacks={s['fallbacks']} slack_steps={s['slack_steps']} "
            f"clearance_obstacle={_fmt(s['min_clearance_obstacle'], '.3f', 'm')} "
            f"clearance_border={_fmt(s['min_clearance_border'], '.3f', 'm')} "
            f"{traffic}time_to_goal={_fmt(s['time_to_goal'], '.1f')} "
            f"min_h_obstacle={_fmt(s['min_h_obstacle'], '.4f')} min_h_border={_fmt(s['min_h_border'], '.4f')} "
            f"solve_ms_median={_fmt(s['solve_ms_median'], '.2f')}")


def summary_title(s: dict[str, Any]) -> str:
    """A summary as a figure title (two short lines)."""
    verdict = {"success": f"success: safe, reached the goal in {_fmt(s['time_to_goal'], '.1f')} s",
               "unsafe": "UNSAFE: a barrier was violated",
               "stalled": f"STALLED: safe, no progress over the last {s['stall_window']:g} s",
               "timeout": f"TIMEOUT: safe, goal not reached in {_fmt(s['t_max'], 'g')} s"}[s["outcome"]]
    return (f"{s['scenario']} / {s['label']}: {verdict}\n"
            f"fallbacks {s['fallbacks']}, slack steps {s['slack_steps']}; least clearance "
            f"{_fmt(s['min_clearance_obstacle'], '.3f', ' m')} to obstacles, "
            f"{_fmt(s['min_clearance_border'], '.3f', ' m')} to banks"
            + ("" if s.get("min_clearance_traffic") is None
               else f", {_fmt(s['min_clearance_traffic'], '.3f', ' m')} to traffic"))
