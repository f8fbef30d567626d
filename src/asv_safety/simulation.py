"""The closed loop: plant, sensors/estimator, controller, and the run's metrics.

Data flow one way: the controller only sees the estimate; the plant (its own
:class:`~asv_safety.model.CyberShipII` instance) integrates the continuous
dynamics with the flow evaluated at the vessel's position at every RK4 stage.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._ops import NUMPY
from .control import Controller, make_controller
from .control.base import StepInfo
from .disturbance import FlowField
from .estimation import Estimator, PerfectSensors, make_estimator, make_sensors
from .model import CyberShipII, rk4, vessel_rhs
from .planning import Route, plan_route, wrap_angle
from .scenario import Scenario

__all__ = ["Plant", "Result", "simulate", "goal_error"]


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
    ``F``, ``solve_ms`` and the per-step lists have ``K`` rows.
    """

    scenario: Scenario
    mode: str
    seed: int
    t: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    w_hat: np.ndarray
    w: np.ndarray
    gust: np.ndarray
    F: np.ndarray
    solve_ms: np.ndarray
    infos: list[StepInfo]
    route: Route | None
    h: np.ndarray
    reached_goal: bool
    time_to_goal: float | None
    build_s: float = 0.0
    P: np.ndarray | None = None
    """Estimate covariances of ``[x, w]`` at each instant, shape (K+1, 8, 8); ``None`` without estimator."""
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.F)

    @property
    def barrier_names(self) -> list[str]:
        return self.scenario.barrier_set().names

    @property
    def safe(self) -> bool:
        """Every barrier ``h >= 0`` at every sample of the true trajectory."""
        return bool(self.h.size == 0 or np.min(self.h) >= 0.0)

    def summary(self) -> dict[str, Any]:
        """The metrics of ``summary.json`` (SPEC section 7)."""
        bs = self.scenario.barrier_set()
        obst, bord = self.h[:, bs.is_obstacle], self.h[:, ~bs.is_obstacle]
        solve = self.solve_ms
        slack = np.array([i.slack_max for i in self.infos]) if self.infos else np.zeros(0)
        fallbacks = Counter(i.fallback for i in self.infos if i.fallback)
        statuses = Counter(i.status.value for i in self.infos)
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
            "min_h_obstacle": _min(obst),
            "min_h_border": _min(bord),
            "steps": self.steps,
            "t_final": float(self.t[-1]),
            "solve_ms_median": float(np.median(solve)) if solve.size else None,
            "solve_ms_p95": float(np.percentile(solve, 95)) if solve.size else None,
            "solve_ms_max": float(np.max(solve)) if solve.size else None,
            "slack_max": float(np.max(slack, initial=0.0)),
            "slack_steps": int(np.sum(slack > 1e-6)),
            "fallbacks": int(sum(fallbacks.values())),
            "fallback_kinds": dict(fallbacks),
            "fallback_reasons": dict(Counter((i.reason or "").split(" (")[0] for i in self.infos if i.fallback)),
            "statuses": dict(statuses),
            "path_length": path,
            "route_length": self.route.length if self.route is not None else None,
            "control_effort": float(np.sum(self.F**2) * self.scenario.controller.dt),
            "input_roughness": float(np.sum(np.diff(self.F, axis=0) ** 2)) if len(self.F) > 1 else 0.0,
            "build_s": self.build_s,
        }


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
    t0 = time.perf_counter()
    if controller is None:
        controller = make_controller(scenario, mode)
    else:
        mode = getattr(controller, "mode", mode)
    build_s = time.perf_counter() - t0
    if plant is None:
        plant = Plant(CyberShipII(scenario.vessel), scenario.flow_field(), dt, scenario.simulation.substeps)
    if estimator is None:
        estimator = make_estimator(scenario, rng_prior)
    if sensors is None:
        sensors = make_sensors(scenario, rng_sensors) if scenario.estimator.enabled else PerfectSensors()
    gust_sigma = scenario.flow.gust_sigma
    route = getattr(getattr(controller, "reference", None), "route", None)
    if route is None and scenario.controller.reference == "path":
        route = plan_route(scenario)
    controller.reset()
    horizon_t = scenario.simulation.t_max if t_max is None else float(t_max)
    k_max = int(math.floor(horizon_t / dt + 1e-9))
    goal = scenario.x_goal
    tol = scenario.goal.tolerance

    x = scenario.x0.copy()
    ts, xs, xhs, whs, ws, gs, Fs, ms, infos, Ps = [], [], [], [], [], [], [], [], [], []
    estimator.reset(0.0, x, plant.flow(x[:2]))
    F_prev: np.ndarray | None = None
    reached, t_goal = False, None
    for k in range(k_max + 1):
        t = k * dt
        w_true = plant.flow(x[:2])
        x_hat, w_hat = estimator.step(t, F_prev, sensors.measure(t, x, w_true))
        cov = getattr(estimator, "covariance", None)
        Ps.append(cov)
        ts.append(t)
        xs.append(x)
        xhs.append(x_hat)
        whs.append(w_hat)
        ws.append(w_true)
        if goal_error(x, goal) < tol:
            reached, t_goal = True, t
            gs.append(np.zeros(2))
            break
        if k == k_max:
            gs.append(np.zeros(2))
            break
        F, info = controller.step(x_hat, w_hat, position_cov=None if cov is None else cov[:2, :2])
        gust = rng_gusts.normal(0.0, gust_sigma, 2) if gust_sigma > 0.0 else np.zeros(2)
        gs.append(gust)
        Fs.append(np.asarray(F, dtype=float))
        ms.append(1e3 * info.solve_time)
        infos.append(info)
        x = plant.step(x, F, gust)
        F_prev = F
    X = np.array(xs)
    h = scenario.barrier_set().values(X[:, :2])
    return Result(
        scenario=scenario, mode=mode, seed=seed, t=np.array(ts), x=X, x_hat=np.array(xhs), w_hat=np.array(whs),
        w=np.array(ws), gust=np.array(gs), F=np.array(Fs).reshape(-1, 3), solve_ms=np.array(ms), infos=infos,
        route=route, h=h, reached_goal=reached, time_to_goal=t_goal, build_s=build_s,
        P=None if any(p is None for p in Ps) else np.array(Ps),
    )
