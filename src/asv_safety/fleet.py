r"""Several vessels of ours in one channel: each with its own estimator and controller, stepped together.

A scenario's ``[start]``/``[goal]`` vessel is the fleet's first member; each ``[[fleet]]`` table
adds one more (:class:`FleetVessel`: a name, a start and a goal), with the scenario's hull,
controller and estimator settings. :func:`simulate_fleet` runs them in one loop. At every step
each vessel is told where the others are, as traffic:

- the scripted ``[[traffic]]``, observed as usual (:func:`~asv_safety.traffic.observe_traffic`);
- every other member's **broadcast**: its own estimate of its position and earth-frame velocity,
  with three standard deviations of its position estimate (the largest axis) as the observation
  noise's margin (:class:`~asv_safety.traffic.TrafficObservation`);
- with ``controller.share_plans`` in ``filter`` mode, every other member's **plan**: the plan it
  is committed to (:meth:`~asv_safety.control.filter_mode.FilterController.shared_plan`: its
  nominal rollout and the spread of its rollouts under the disturbance set's corners, ending at
  rest), which the forecast follows instead of a straight course.

So each member holds every barrier of the scenario and keeps its hull clear of the others' enclosing
circles through the traffic rows of its mode (``docs/traffic.md``; in ``filter``, each of its hull's
circles). A member that has reached its goal
is held there (its state frozen, at rest) and broadcasts a vessel at rest. The members act in
turn within a step: with shared plans, each one is told the plans the members before it
committed at this step and those of the members after it from the step before, so every pair's
plans were checked against each other by the later of the two (a pairing, not a recursive
certificate between members: ``docs/traffic.md`` says where it falls short). Without them (the
default, and every mode but ``filter``, whose plans do not end at rest), the forecast is a
straight course at any speed up to the present one, which a member that gives way does not keep. ``docs/traffic.md``
(*Several own vessels*) gives what each covers, and where shared plans stall.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _checks as check
from ._files import atomic_write_text, safe_file_name
from .control import make_controller
from .control.filter_mode import FilterController
from .estimation import make_estimator, make_sensors
from .hull import Hull, vessel_hull
from .margins import largest_position_sigma
from .model import CyberShipII
from .planning import plan_route
from .result import Result
from .scenario_tables import goal_error
from .simulation import Plant, Recorder
from .traffic import SharedPlan, TrafficObservation, observe_traffic

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["FleetResult", "broadcast", "simulate_fleet"]


def broadcast(x_hat: np.ndarray, cov: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A member's broadcast: position (2,), earth-frame velocity (2,), position standard deviation (m) and
    heading (rad).
    """
    c, s = math.cos(x_hat[2]), math.sin(x_hat[2])
    vel = np.array([c * x_hat[3] - s * x_hat[4], s * x_hat[3] + c * x_hat[4]])
    return np.asarray(x_hat[:2], dtype=float).copy(), vel, largest_position_sigma(cov), float(x_hat[2])


def _observation(scripted: TrafficObservation | None, others: list[tuple[np.ndarray, np.ndarray, float, float]],
                 names: list[str], radius: float, plans: list[SharedPlan | None] | None = None) -> TrafficObservation:
    """The scripted traffic's observation followed by the other members' broadcasts (and plans, when shared)."""
    plans = [None] * len(others) if plans is None else list(plans)
    pos = [o[0] for o in others]
    vel = [o[1] for o in others]
    sig = [(o[2], 0.0) for o in others]
    heading = [o[3] for o in others]
    # a member at rest is not forecast to leave at any moment, as scripted traffic is: when it leaves,
    # its own certificate keeps it clear of the others' courses (the obligation is the mover's)
    leave = [False] * len(others)
    # a member is forecast as its enclosing circle (its circles are not broadcast): no size for a cover
    size = [(math.nan, math.nan)] * len(others)
    if scripted is not None:
        pos, vel = list(scripted.position) + pos, list(scripted.velocity) + vel
        heading = list(scripted.heading) + heading
        leave = list(scripted.may_leave) + leave
        size = [tuple(s) for s in scripted.size] + size
        sig = [tuple(s) for s in scripted.sigma] + sig
        names = list(scripted.names) + names
        radii = list(scripted.radius) + [radius] * len(others)
        plans = [None] * len(scripted) + plans
    else:
        radii = [radius] * len(others)
    return TrafficObservation(np.array(pos, dtype=float).reshape(-1, 2), np.array(vel, dtype=float).reshape(-1, 2),
                              np.array(radii, dtype=float), np.array(sig, dtype=float).reshape(-1, 2), tuple(names),
                              np.array(heading, dtype=float), np.array(leave, dtype=bool),
                              np.array(size, dtype=float).reshape(-1, 2),
                              tuple(plans) if any(p is not None for p in plans) else None)


@dataclass
class FleetResult:
    """The runs of a fleet, one :class:`~asv_safety.result.Result` per member, on one clock.

    Attributes
    ----------
    results : list of Result
        In the fleet's order (the scenario's own vessel first).
    names : list of str
    separation : ndarray, shape (K+1, n_pairs)
        The distance of the hull covers (m) of every pair ``(i, j)``, ``i < j``, at every instant of
        the longest run (a finished member stays where it stopped): the largest over the covers of
        the two (the enclosing circle, or the circles at the vessel's heading), each a lower bound of
        the hulls' distance.
    """

    results: list[Result]
    names: list[str]
    separation: np.ndarray = field(repr=False)

    @property
    def pairs(self) -> list[tuple[int, int]]:
        """The pairs ``(i, j)``, ``i < j``, in the columns' order."""
        n = len(self.results)
        return [(i, j) for i in range(n) for j in range(i + 1, n)]

    @property
    def safe(self) -> bool:
        """Every member safe, and no pair ever closer than the sum of their hull radii."""
        return all(r.safe for r in self.results) and bool(np.all(self.separation >= 0.0))

    def summary(self) -> dict[str, Any]:
        """``fleet.json``: every member's summary, the least separation of every pair, the verdict."""
        return {"vessels": {n: r.summary() for n, r in zip(self.names, self.results, strict=True)},
                "min_separation": {f"{self.names[i]}|{self.names[j]}": float(self.separation[:, c].min())
                                   for c, (i, j) in enumerate(self.pairs)},
                "safe": self.safe, "reached_goal": all(r.reached_goal for r in self.results)}

    def save(self, directory: str | Path, plot: bool = True) -> dict[str, Any]:
        """Each member's run in ``directory/<name>/`` (:meth:`Result.save`) and ``fleet.json``."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        for name, r in zip(self.names, self.results, strict=True):
            r.save(out / safe_file_name(name), plot=plot)
        summary = self.summary()
        atomic_write_text(out / "fleet.json", json.dumps(summary, indent=2, default=str) + "\n")
        return summary


def _separation(results: list[Result], hull: Hull) -> np.ndarray:
    """Every pair's separation (K, n_pairs), m: the distance of their hull covers, each vessel's cover its
    enclosing circle or (a hull of several circles) its circles at its heading, the nearest two circles'
    distance less their radii, and of the four pairings of covers the largest (each covers its hull, so
    each is a lower bound of the hulls' distance). A member that has finished stays where it is.
    """
    n, K = len(results), max(len(r.t) for r in results)
    X = np.array([np.vstack([r.x[:, :3], np.repeat(r.x[-1:, :3], K - len(r.t), axis=0)]) for r in results])
    covers = [(X[..., None, :2], hull.enclosing)]  # (n, K, n_c, 2) centres and their radius
    if not hull.rotation_invariant:
        covers.append((hull.centres(X[..., :2], X[..., 2]), hull.radius))

    def apart(i: int, j: int) -> np.ndarray:
        best = np.full(K, -np.inf)
        for Qi, ri in covers:
            for Qj, rj in covers:
                gap = np.linalg.norm(Qi[i][:, :, None, :] - Qj[j][:, None, :, :], axis=-1)
                best = np.maximum(best, gap.reshape(K, -1).min(axis=1) - ri - rj)
        return best

    cols = [apart(i, j) for i in range(n) for j in range(i + 1, n)]
    return np.column_stack(cols) if cols else np.zeros((K, 0))


def simulate_fleet(scenario: Scenario, mode: str | None = None, seed: int | None = None,
                   t_max: float | None = None) -> FleetResult:
    """Run every member of the scenario's fleet together (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
        With one or more ``[[fleet]]`` members.
    mode : str, optional
        Every member's mode (the scenario's by default).
    seed : int, optional
        The run's seed; each member draws its noise from its own stream of it.
    t_max : float, optional
        Override of ``simulation.t_max`` (s).

    Returns
    -------
    FleetResult
    """
    mode = scenario.controller.mode if mode is None else mode
    seed = scenario.simulation.seed if seed is None else check.integer("seed", seed, 0)
    horizon_t = scenario.simulation.t_max if t_max is None else check.positive("t_max", t_max)
    share_plans = scenario.controller.share_plans
    members = [scenario.member(i) for i in range(1 + len(scenario.fleet))]
    names = [scenario.member_name(i) for i in range(len(members))]
    streams = np.random.default_rng(seed).spawn(len(members) + 1)
    run = [_Member(sc, scenario.for_member(i), mode, streams[i]) for i, sc in enumerate(members)]
    dt = scenario.controller.dt
    for k in range(int(math.floor(horizon_t / dt + 1e-9)) + 1):
        t = k * dt
        for m in run:
            m.sense(t)
        scripted = observe_traffic(scenario.traffic, t, streams[-1]) if scenario.traffic else None
        said = [m.said() for m in run]
        plans = [m.plan(t) if share_plans else None for m in run]
        for i, m in enumerate(run):
            if m.done:
                continue
            others = [s for j, s in enumerate(said) if j != i]
            told = [p for j, p in enumerate(plans) if j != i]
            m.act(t, k, horizon_t, _observation(scripted, others, [n for j, n in enumerate(names) if j != i],
                                                 scenario.vessel.hull_radius, told))
            if share_plans:  # in turn: the members after it plan against the plan it has just committed
                plans[i] = m.plan(t)
        if all(m.done for m in run):
            break
    results = [m.result(seed, horizon_t) for m in run]
    return FleetResult(results, names, _separation(results, vessel_hull(scenario.vessel)))


class _Member:
    """One member's plant, sensors, estimator, controller and record."""

    def __init__(self, sc: Scenario, control_sc: Scenario, mode: str, rng: np.random.Generator) -> None:
        r_sensors, self.r_gusts, r_prior = rng.spawn(3)
        self.sc, self.mode = sc, mode
        self.route = plan_route(sc) if sc.controller.reference == "path" else None
        t0 = time.perf_counter()
        self.controller = make_controller(control_sc, mode, route=self.route)
        self.build_s = time.perf_counter() - t0
        self.plant = Plant(CyberShipII(sc.vessel), sc.flow_field(), sc.controller.dt, sc.simulation.substeps)
        self.estimator, self.sensors = make_estimator(sc, r_prior), make_sensors(sc, r_sensors)
        self.controller.reset()
        self.x = sc.x0.copy()
        self.estimator.reset(0.0, self.x)
        self.rec, self.F_prev, self.done, self.t_goal = Recorder(), None, False, None
        self.committed: tuple[float, SharedPlan] | None = None  # (when, plan) of the latest committed plan

    def sense(self, t: float) -> None:
        """Measure and estimate at ``t`` (a finished member is not recorded any more)."""
        if self.done:
            return
        w = self.plant.flow(self.x[:2])
        self.x_hat, self.w_hat = self.estimator.step(t, self.F_prev, self.sensors.measure(t, self.x, w))
        self.cov = getattr(self.estimator, "covariance", None)
        self.rec.instant(t, self.x, self.x_hat, self.w_hat, w, self.cov)
        if goal_error(self.x, self.sc.x_goal) < self.sc.goal.tolerance:
            self.done, self.t_goal = True, t
            self.rec.last_instant()

    def said(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The broadcast: at rest where it stopped once finished."""
        if self.done:
            return self.x[:2].copy(), np.zeros(2), 0.0, float(self.x[2])
        return broadcast(self.x_hat, self.cov)

    def plan(self, t: float) -> SharedPlan | None:
        """The plan it tells the others at ``t``: its latest committed plan, aged (none once finished)."""
        if self.done or self.committed is None:
            return None
        made, plan = self.committed
        return plan.aged(t - made)

    def act(self, t: float, k: int, horizon_t: float, traffic: TrafficObservation) -> None:
        """Control and integrate over one period (the last instant ends the run)."""
        if t + 1e-9 >= horizon_t:
            self.done = True
            self.rec.last_instant()
            return
        cov = None if self.cov is None else self.cov[:6, :6]
        flow = {"flow": self.estimator.flow_prediction} if self.sc.controller.flow_model == "prediction" else {}
        F, info = self.controller.step(self.x_hat, self.w_hat, state_cov=cov, traffic=traffic, **flow)
        # only the filter's plans end at rest (the other modes' run on past their horizon)
        if self.sc.controller.share_plans and isinstance(self.controller, FilterController):
            shared = self.controller.shared_plan(F)
            self.committed = None if shared is None else (t, shared)
        sigma = self.sc.flow.gust_sigma
        gust = self.r_gusts.normal(0.0, sigma, 2) if sigma > 0.0 else np.zeros(2)
        self.rec.step(F, gust, info)
        self.x = self.plant.step(self.x, F, gust)
        self.F_prev = F

    def result(self, seed: int, horizon_t: float) -> Result:
        """The member's run."""
        return self.rec.result(self.sc, self.mode, seed, self.route, self.build_s, self.t_goal is not None,
                               self.t_goal, horizon_t, self.controller)
