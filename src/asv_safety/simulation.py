"""The closed loop: plant, sensors/estimator, controller, and the run's metrics.

Data flow one way: the controller only sees the estimate; the plant (its own
:class:`~asv_safety.model.CyberShipII` instance) integrates the continuous
dynamics with the flow evaluated at the vessel's position at every RK4 stage.
The route is planned once here and handed to the controller.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ._ops import NUMPY
from .control import Controller, StepInfo, make_controller
from .disturbance import FlowField
from .estimation import Estimator, make_estimator, make_sensors
from .model import CyberShipII, rk4, vessel_rhs, wrap_angle
from .planning import Route, plan_route

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["Plant", "Recorder", "Result", "simulate", "goal_error"]

FALLBACK_RECORDS_KEPT = 50
"""At most this many individual fallback records go into ``summary.json`` (all are counted)."""

STALL_WINDOW = 20.0
"""A run that has not reached its goal is *stalled* when, over its last ``STALL_WINDOW`` seconds, ..."""
STALL_PROGRESS = 0.25
"""... the vessel progressed less than this (m) along its route (towards the goal without a route)."""


class Plant:
    """Simulation truth.

    Parameters
    ----------
    model : CyberShipII
        The plant's own model instance (may differ from the controller's).
    flow : FlowField
        Earth-frame flow force field, evaluated along the path.
    dt : float
        Control period (s); thrust and gust are held over it.
    substeps : int
        RK4 sub-steps per period (>= 4).
    """

    def __init__(self, model: CyberShipII, flow: FlowField, dt: float, substeps: int = 4) -> None:
        self.model = model
        self.flow = flow
        self.dt = dt
        self.substeps = substeps

    def __repr__(self) -> str:
        return f"Plant(flow={self.flow!r}, dt={self.dt}, substeps={self.substeps})"

    def derivatives(self, x: np.ndarray, F: np.ndarray, gust: np.ndarray) -> np.ndarray:
        """State derivative with the flow at the current position plus ``gust``."""
        w = self.flow.expr(x[..., 0:2], NUMPY) + gust
        return vessel_rhs(x, F, w, self.model.params, NUMPY)

    def step(self, x: np.ndarray, F: np.ndarray, gust: np.ndarray | None = None) -> np.ndarray:
        """State after one control period, shape (6,)."""
        g = np.zeros(2) if gust is None else np.asarray(gust, dtype=float)
        F = np.asarray(F, dtype=float)
        return rk4(lambda z: self.derivatives(z, F, g), np.asarray(x, dtype=float), self.dt, self.substeps)


def goal_error(x: np.ndarray, goal: np.ndarray) -> float:
    """6-state error norm with the heading difference wrapped (Algorithm 1)."""
    e = np.asarray(x, dtype=float) - goal
    e[..., 2] = wrap_angle(e[..., 2])
    return float(np.linalg.norm(e))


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

    def __repr__(self) -> str:
        return (f"Result(scenario={self.scenario.name!r}, mode={self.mode!r}, seed={self.seed}, steps={self.steps}, "
                f"safe={self.safe}, reached_goal={self.reached_goal}, time_to_goal={self.time_to_goal})")

    @property
    def steps(self) -> int:
        """Control steps taken."""
        return len(self.F)

    @property
    def safe(self) -> bool:
        """Every barrier ``h >= 0`` at every sample of the true trajectory."""
        return bool(self.h.size == 0 or np.min(self.h) >= 0.0)

    def progress(self, k0: int, k1: int) -> float:
        """Progress (m) from instant ``k0`` to ``k1``: along the route, or towards the goal without one."""
        a, b = self.x[k0, :2], self.x[k1, :2]
        if self.route is not None:
            return float(self.route.project(b) - self.route.project(a))
        goal = self.scenario.x_goal[:2]
        return float(np.linalg.norm(a - goal) - np.linalg.norm(b - goal))

    @property
    def stalled(self) -> bool:
        """The goal was not reached and the last :data:`STALL_WINDOW` s brought less than
        :data:`STALL_PROGRESS` m of progress (never true for a run shorter than the window).
        """
        if self.reached_goal or self.t[-1] - self.t[0] < STALL_WINDOW - 1e-9:
            return False
        k0 = int(np.searchsorted(self.t, self.t[-1] - STALL_WINDOW - 1e-9))
        return self.progress(k0, len(self.t) - 1) < STALL_PROGRESS

    def summary(self) -> dict[str, Any]:
        """The metrics of ``summary.json``."""
        obst, bord = self.h[:, self.is_obstacle], self.h[:, ~self.is_obstacle]
        solve = self.solve_ms
        slack = np.array([i.slack_max for i in self.infos]) if self.infos else np.zeros(0)
        records = [(k, i.fallback) for k, i in enumerate(self.infos) if i.fallback is not None]
        path = float(np.sum(np.linalg.norm(np.diff(self.x[:, :2], axis=0), axis=1)))

        def _min(a: np.ndarray) -> float | None:
            return float(np.min(a)) if a.size else None

        return {
            "scenario": self.scenario.name,
            "mode": self.mode,
            "seed": self.seed,
            "reached_goal": self.reached_goal,
            "time_to_goal": self.time_to_goal,
            "safe": self.safe,
            "stalled": self.stalled,
            "min_h_obstacle": _min(obst),
            "min_h_border": _min(bord),
            "steps": self.steps,
            "t_final": float(self.t[-1]),
            "solve_ms_median": float(np.median(solve)) if solve.size else None,
            "solve_ms_p95": float(np.percentile(solve, 95)) if solve.size else None,
            "solve_ms_max": float(np.max(solve)) if solve.size else None,
            "slack_max": float(np.max(slack, initial=0.0)),
            "slack_steps": int(np.sum(slack > 1e-6)),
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
            "control_effort": float(np.sum(self.F**2) * self.dt),
            "input_roughness": float(np.sum(np.diff(self.F, axis=0) ** 2)) if len(self.F) > 1 else 0.0,
            "build_s": self.build_s,
        }


class Recorder:
    """Collects a run instant by instant and turns it into a :class:`Result`."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.x_hat: list[np.ndarray] = []
        self.w_hat: list[np.ndarray] = []
        self.w: list[np.ndarray] = []
        self.P: list[np.ndarray | None] = []
        self.gust: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.solve_ms: list[float] = []
        self.infos: list[StepInfo] = []

    def instant(self, t: float, x: np.ndarray, x_hat: np.ndarray, w_hat: np.ndarray, w: np.ndarray,
                P: np.ndarray | None) -> None:
        """What is known at ``t``: truth, estimate, true flow, covariance."""
        self.t.append(t)
        self.x.append(x)
        self.x_hat.append(x_hat)
        self.w_hat.append(w_hat)
        self.w.append(w)
        self.P.append(P)

    def step(self, F: np.ndarray, gust: np.ndarray, info: StepInfo) -> None:
        """What was applied over the period that starts at the last instant."""
        self.gust.append(gust)
        self.F.append(np.asarray(F, dtype=float))
        self.solve_ms.append(1e3 * info.step_time)
        self.infos.append(info)

    def last_instant(self) -> None:
        """The run ends at the last instant: no thrust, no gust over a period that is not simulated."""
        self.gust.append(np.zeros(2))

    def result(self, scenario: Scenario, mode: str, seed: int, route: Route | None, build_s: float,
               reached: bool, t_goal: float | None) -> Result:
        """The finished run, with the barrier values of the true trajectory."""
        X = np.array(self.x)
        barriers = scenario.barrier_set()
        return Result(
            scenario=scenario, mode=mode, seed=seed, dt=scenario.controller.dt, t=np.array(self.t), x=X,
            x_hat=np.array(self.x_hat), w_hat=np.array(self.w_hat), w=np.array(self.w), gust=np.array(self.gust),
            F=np.array(self.F).reshape(-1, 3), solve_ms=np.array(self.solve_ms), infos=self.infos, route=route,
            h=barriers.values(X[:, :2]), barrier_names=barriers.names, is_obstacle=barriers.is_obstacle,
            reached_goal=reached, time_to_goal=t_goal, build_s=build_s,
            P=None if any(p is None for p in self.P) else np.array(self.P),
        )


def simulate(scenario: Scenario, mode: str | None = None, seed: int | None = None, *,
             controller: Controller | None = None, estimator: Estimator | None = None, sensors: Any = None,
             plant: Plant | None = None, t_max: float | None = None) -> Result:
    """Run the closed loop of a scenario.

    Parameters
    ----------
    scenario : Scenario
    mode : str, optional
        Controller mode; the scenario's by default. Ignored when ``controller`` is given.
    seed : int, optional
        Seed of the run's random generator; the scenario's by default.
    controller, estimator, sensors, plant : optional
        Replace the scenario's defaults (e.g. a plant with mismatched parameters). An
        estimator given without sensors gets the scenario's sensors.
    t_max : float, optional
        Override of ``simulation.t_max`` (s).

    Returns
    -------
    Result
    """
    mode = scenario.controller.mode if mode is None else mode
    seed = scenario.simulation.seed if seed is None else int(seed)
    # independent streams: sensor noise, plant gusts, the estimator's prior draw
    rng_sensors, rng_gusts, rng_prior = np.random.default_rng(seed).spawn(3)
    dt = scenario.controller.dt
    route = plan_route(scenario) if scenario.controller.reference == "path" else None
    t0 = time.perf_counter()
    if controller is None:
        controller = make_controller(scenario, mode, route=route)
    else:
        mode = getattr(controller, "mode", mode)
    build_s = time.perf_counter() - t0
    if plant is None:
        plant = Plant(CyberShipII(scenario.vessel), scenario.flow_field(), dt, scenario.simulation.substeps)
    estimator = make_estimator(scenario, rng_prior) if estimator is None else estimator
    sensors = make_sensors(scenario, rng_sensors) if sensors is None else sensors
    controller.reset()
    rec, reached, t_goal = _loop(scenario, controller, estimator, sensors, plant, rng_gusts,
                                 scenario.simulation.t_max if t_max is None else float(t_max))
    return rec.result(scenario, mode, seed, route, build_s, reached, t_goal)


def _loop(scenario: Scenario, controller: Controller, estimator: Estimator, sensors: Any, plant: Plant,
          rng_gusts: np.random.Generator, horizon_t: float) -> tuple[Recorder, bool, float | None]:
    """The closed loop until the goal or ``horizon_t``: sense, estimate, control, integrate."""
    dt, gust_sigma = scenario.controller.dt, scenario.flow.gust_sigma
    k_max = int(math.floor(horizon_t / dt + 1e-9))
    goal, tol = scenario.x_goal, scenario.goal.tolerance

    rec = Recorder()
    x = scenario.x0.copy()
    estimator.reset(0.0, x)
    F_prev: np.ndarray | None = None
    reached, t_goal = False, None
    for k in range(k_max + 1):
        t = k * dt
        w_true = plant.flow(x[:2])
        x_hat, w_hat = estimator.step(t, F_prev, sensors.measure(t, x, w_true))
        cov = getattr(estimator, "covariance", None)
        rec.instant(t, x, x_hat, w_hat, w_true, cov)
        if goal_error(x, goal) < tol:
            reached, t_goal = True, t
        if reached or k == k_max:
            rec.last_instant()
            break
        F, info = controller.step(x_hat, w_hat, state_cov=None if cov is None else cov[:6, :6])
        gust = rng_gusts.normal(0.0, gust_sigma, 2) if gust_sigma > 0.0 else np.zeros(2)
        rec.step(F, gust, info)
        x = plant.step(x, F, gust)
        F_prev = F
    return rec, reached, t_goal
