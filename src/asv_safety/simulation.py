"""The closed loop: plant, sensors/estimator, controller; it returns a :class:`~asv_safety.result.Result`.

Data flow one way: the controller only sees the estimate; the plant (its own
:class:`~asv_safety.model.CyberShipII` instance) integrates the continuous
dynamics with the flow evaluated at the vessel's position at every RK4 stage.
The route is planned once here and handed to the controller.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _checks as check
from . import limits
from ._ops import NUMPY
from .control import Controller, StepInfo, make_controller
from .disturbance import FlowField
from .errors import ConfigError, RobustnessWarning
from .estimation import Estimator, make_estimator, make_sensors
from .model import CyberShipII, rk4, vessel_rhs
from .planning import Route, plan_route
from .result import Result
from .scenario import goal_error
from .traffic import observe_traffic

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["Plant", "Recorder", "Result", "simulate", "goal_error"]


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
               reached: bool, t_goal: float | None, t_max: float | None = None, controller: Any = None) -> Result:
        """The finished run, with the barrier values and clearances of the true trajectory (and the routes
        ``controller``'s reference planned again).
        """
        reference = getattr(getattr(controller, "nominal", controller), "reference", None)
        X = np.array(self.x)
        barriers = scenario.barrier_set()
        return Result(
            scenario=scenario, mode=mode, seed=seed, dt=scenario.controller.dt, t=np.array(self.t), x=X,
            x_hat=np.array(self.x_hat), w_hat=np.array(self.w_hat), w=np.array(self.w), gust=np.array(self.gust),
            F=np.array(self.F).reshape(-1, 3), solve_ms=np.array(self.solve_ms), infos=self.infos, route=route,
            h=barriers.values(X[:, :2], X[:, 2]), barrier_names=barriers.names, is_obstacle=barriers.is_obstacle,
            reached_goal=reached, time_to_goal=t_goal, build_s=build_s,
            P=None if any(p is None for p in self.P) else np.array(self.P),
            clearance=barriers.clearances(X[:, :2], X[:, 2]), t_max=t_max,
            replanned=tuple(getattr(reference, "routes", ())[1:]),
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

    Raises
    ------
    ConfigError
        On a ``t_max`` or ``seed`` override that is invalid or over the limits of
        :mod:`~asv_safety.limits`, or a scenario with a fleet.

    Warns
    -----
    RobustnessWarning
        A robust mode on a scenario whose thrust cannot reject its disturbance set.
    """
    if scenario.fleet:
        raise ConfigError(f"{scenario.name} has a [[fleet]]: use asv_safety.fleet.simulate_fleet", field="fleet")
    mode = scenario.controller.mode if mode is None else mode
    seed = scenario.simulation.seed if seed is None else check.integer("seed", seed, 0)
    if t_max is not None:
        t_max = check.positive("t_max", t_max)
        limits.check_run_length(t_max, scenario.controller.dt, scenario.simulation.substeps, where="t_max")
    if mode in limits.ROBUST_MODES and (why := limits.robust_authority(scenario)) is not None:
        warnings.warn(f"{scenario.name} / {mode}: {why}", RobustnessWarning, stacklevel=2)
    # independent streams: sensor noise, plant gusts, the estimator's prior draw
    rng_sensors, rng_gusts, rng_prior, rng_traffic = np.random.default_rng(seed).spawn(4)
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
    horizon_t = scenario.simulation.t_max if t_max is None else t_max
    rec, reached, t_goal = _loop(scenario, controller, estimator, sensors, plant, (rng_gusts, rng_traffic), horizon_t)
    return rec.result(scenario, mode, seed, route, build_s, reached, t_goal, horizon_t, controller)


def _loop(scenario: Scenario, controller: Controller, estimator: Estimator, sensors: Any, plant: Plant,
          rngs: tuple[np.random.Generator, np.random.Generator], horizon_t: float
          ) -> tuple[Recorder, bool, float | None]:
    """The closed loop until the goal or ``horizon_t``: sense, estimate, observe the traffic, control,
    integrate (``rngs``: the gusts' and the traffic observation's streams).
    """
    rng_gusts, rng_traffic = rngs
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
        seen = {"traffic": observe_traffic(scenario.traffic, t, rng_traffic)} if scenario.traffic else {}
        if scenario.controller.flow_model == "prediction":
            seen["flow"] = estimator.flow_prediction
        F, info = controller.step(x_hat, w_hat, state_cov=None if cov is None else cov[:6, :6], **seen)
        gust = rng_gusts.normal(0.0, gust_sigma, 2) if gust_sigma > 0.0 else np.zeros(2)
        rec.step(F, gust, info)
        x = plant.step(x, F, gust)
        F_prev = F
    return rec, reached, t_goal
