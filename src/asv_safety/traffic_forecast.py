r"""What a controller assumes of the traffic: where each vessel can be :math:`\tau` seconds ahead.

From an observation (:class:`~asv_safety.traffic.TrafficObservation`: position :math:`c_0`,
velocity :math:`v_0`, heading :math:`\psi_0`), a :class:`TrafficForecast` bounds where the
vessel can be after :math:`\tau` seconds:

.. math::

    c(\tau) \in \mathcal{C}(\tau) = \{c_0 + s\,\bar v_0 \tau : s \in [0, 1]\}
      \oplus \mathcal{B}\big(\rho_0 + \dot\rho\,\tau\big),
    \qquad
    \bar v_0 = v_0 + v_{dep}\,\max\!\big(0,\ 1 - (\lVert v_0\rVert - 3\sigma_v)^+ / v_{rest}\big)
               \begin{pmatrix}\cos\psi_0\\ \sin\psi_0\end{pmatrix},

the segment it sweeps when it keeps its heading at any speed between a stop and its present
one (exact for a vessel that goes straight, slows down or stops), inflated by a base margin
:math:`\rho_0` (observation noise, three standard deviations) and a margin that grows at the
rate :math:`\dot\rho` (m/s) for what the segment does not cover: a turn at a waypoint, a speed
increase. A vessel at rest (slower than :data:`REST_SPEED`) may leave at any moment: its
segment is the one it sweeps leaving along its heading at up to the departure speed
:math:`v_{dep}` (``controller.traffic_departure``), blended continuously into the moving
vessel's segment as its observed speed (less three standard deviations of its noise) grows
to :data:`REST_SPEED`. A vessel that may not leave (moored, or a member of our fleet) stays.
A vessel that broadcasts its plan (:class:`~asv_safety.traffic.SharedPlan`, a member of our
fleet in ``filter`` mode) is forecast along it instead: :math:`c(\tau) \in \mathcal{B}(c_p(\tau),
\rho_0 + s(\tau) + \dot\rho\,\tau)`, with :math:`c_p` the plan's point and :math:`s` its spread,
held at the plan's end (a held point must stay clear of the rest of the plan and of that end).
The clearance of our hull to it,

.. math::

    d_t(p, \tau) = \operatorname{dist}\big(p, [c_0, c_0 + \bar v_0 \tau]\big) - r_t - r_a
                   - \rho_0 - \dot\rho\,\tau ,

is convex in :math:`p` (the distance to a convex set), so a tangent bounds it from below, and
its square is continuously differentiable, so the DCBF condition of the OCP modes,
:math:`h(x_{k+1}, t_{k+1}) - (1-\gamma) h(x_k, t_k) \ge 0` with
:math:`h = (d_t + r_t + r_a + \rho)^2 / (r_t + r_a + \rho)^2 - 1`, is smooth enough for IPOPT.
``docs/traffic.md`` states what this covers and what it does not.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from ._ops import NUMPY, Ops
from .errors import ConfigError
from .hull import Hull
from .limits import MAX_HEADING
from .traffic import SharedPlan, TrafficObservation

__all__ = ["REST_SPEED", "TrafficForecast", "TrafficModel", "cover", "segment_residual"]

REST_SPEED = 0.05
"""A vessel observed slower than this (m/s) may leave along its heading at the departure speed (the
allowance fades linearly to 0 at this speed, so the forecast is continuous in the observation)."""


def segment_residual(p: Any, a: Any, d: Any, ops: Ops) -> tuple[Any, Any]:
    r"""``p`` less its nearest point on the segment ``[a, a + d]``, written once for NumPy and CasADi.

    :math:`p - a - s^\star d` with :math:`s^\star = \mathrm{clip}((p-a)^\top d /
    (\lVert d\rVert^2 + \epsilon), 0, 1)` (with :math:`d = 0`: :math:`p - a`). Its squared norm,
    the squared distance to the segment, is continuously differentiable in ``p``.

    Returns
    -------
    (rx, ry)
        Its two components (NumPy: broadcast over leading axes).
    """
    ex, ey = ops.get(p, 0) - ops.get(a, 0), ops.get(p, 1) - ops.get(a, 1)
    dx, dy = ops.get(d, 0), ops.get(d, 1)
    s = ops.fmin(ops.fmax((ex * dx + ey * dy) / (dx * dx + dy * dy + 1e-12), 0.0), 1.0)
    return ex - s * dx, ey - s * dy


@dataclass(frozen=True)
class TrafficForecast:
    r"""The sets :math:`\mathcal{C}(\tau)` of the module docstring, for one observation.

    Parameters
    ----------
    observation : TrafficObservation
    hull_radius : float
        Our hull's ``r_a`` (m).
    margin : float
        A base margin added to every traffic vessel (m).
    rate : float
        :math:`\dot\rho`, the margin's growth with the prediction time (m/s).
    hold_time : float
        How far ahead (s) the hold of a certified plan must stay clear of each vessel's forecast.
    departure : float
        :math:`v_{dep}` (m/s): the speed at which a vessel at rest may leave along its heading (0: it
        stays; so does a vessel that may not leave, and every vessel of an observation without headings).
    """

    observation: TrafficObservation
    hull_radius: float
    margin: float  # no defaults: a forecast is made by TrafficModel.forecast, which holds them
    rate: float
    hold_time: float
    departure: float

    def __len__(self) -> int:
        return len(self.observation)

    @property
    def names(self) -> list[str]:
        """``traffic[i]`` names (or the scenario's labels)."""
        return list(self.observation.names)

    def growth(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R_0, R_dot)``, shape (n,) each: the inflated radius is ``R_0 + R_dot * tau`` (m), with
        ``R_0 = r_t + r_a + rho_0 + 3 sigma_p`` and ``R_dot = rate + 3 sigma_v``.
        """
        obs = self.observation
        return (obs.radius + self.hull_radius + self.margin + 3.0 * obs.sigma[:, 0],
                self.rate + 3.0 * obs.sigma[:, 1])

    def sweep_velocity(self) -> np.ndarray:
        r""":math:`\bar v_0` of every vessel, shape (n, 2) (m/s): the observed velocity plus the departure
        allowance of a vessel at rest (see the module docstring).
        """
        return self._sweep.copy()

    @cached_property
    def _sweep(self) -> np.ndarray:
        # once per forecast: every row, rollout and give-way test of a step asks for it
        obs = self.observation
        v = np.asarray(obs.velocity, dtype=float)
        if self.departure <= 0.0 or obs.heading is None:
            return v
        h = np.asarray(obs.heading, dtype=float)
        # the observed speed less its noise (3 sigma): a vessel at rest read as creeping is still at rest
        speed = np.maximum(0.0, np.linalg.norm(v, axis=1) - 3.0 * obs.sigma[:, 1])
        still = np.maximum(0.0, 1.0 - speed / REST_SPEED)
        if obs.may_leave is not None:
            still = np.where(np.asarray(obs.may_leave, dtype=bool), still, 0.0)
        return v + (self.departure * still)[:, None] * np.column_stack([np.cos(h), np.sin(h)])

    def inflation(self, tau: Any) -> np.ndarray:
        """``R_0 + R_dot * tau``, shape (..., n) for ``tau`` of shape (...)."""
        r0, rdot = self.growth()
        return r0 + rdot * np.asarray(tau, dtype=float)[..., None]

    def parameters(self, extra: float = 0.0) -> np.ndarray:
        """The OCP parameters of every vessel, shape (n, 7): ``(c0x, c0y, vx, vy, R_0 + extra, R_dot, 1)``,
        with ``(vx, vy)`` the swept velocity :meth:`sweep_velocity` (the last entry switches its rows on;
        ``extra``: a further margin, m).
        """
        r0, rdot = self.growth()
        obs = self.observation
        return np.column_stack([obs.position, self._sweep, r0 + extra, rdot, np.ones(len(self))])

    def distances(self, points: Any, tau: Any, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Clearances (m) and their gradients at ``points`` (K, 2), predicted ``tau`` (K,) seconds ahead.

        ``radius``: of a circle of ours of that radius (m) centred at each point, one of the hull's
        circles (:mod:`~asv_safety.hull`), instead of the hull's ``r_a``; the clearance is then larger
        by ``r_a - radius``.

        Returns
        -------
        d : ndarray, shape (K, n)
        grad : ndarray, shape (K, n, 2)
            Unit vectors from the nearest point of each swept segment.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        tau = np.broadcast_to(np.asarray(tau, dtype=float), (len(p),))
        c0, v0 = self.observation.position, self._sweep
        rx, ry = segment_residual(p[:, None, :], c0[None, :, :], v0[None, :, :] * tau[:, None, None], NUMPY)
        r = np.stack([rx, ry], axis=-1)  # (K, n, 2)
        dist = np.sqrt(rx * rx + ry * ry + 1e-24)
        g = r / dist[..., None]
        on = dist < 1e-9  # on the swept segment: any normal of it (the direction is arbitrary there)
        if np.any(on):
            side = np.stack([-v0[:, 1], v0[:, 0]], axis=-1) + np.array([1e-12, 0.0])
            side /= np.linalg.norm(side, axis=-1, keepdims=True)
            g = np.where(on[..., None], np.broadcast_to(side[None], g.shape), g)
        d = dist - self.inflation(tau)
        for i, plan in self._planned():
            d[:, i], g[:, i] = self._plan_distance(i, plan, p, tau)
        return self._own(d, radius), g

    def _own(self, d: np.ndarray, radius: float | None) -> np.ndarray:
        """Clearances ``d`` of the hull's ``r_a`` as those of a circle of ours of ``radius`` (m)."""
        return d if radius is None else d + (self.hull_radius - float(radius))

    def _planned(self) -> list[tuple[int, SharedPlan]]:
        """The vessels that broadcast a plan, with it."""
        plans = self.observation.plans
        return [] if plans is None else [(i, plan) for i, plan in enumerate(plans) if plan is not None]

    def _plan_distance(self, i: int, plan: SharedPlan, p: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""Vessel ``i``'s clearance along its plan: :math:`\lVert p - c(\tau)\rVert - R_0 - s(\tau) - \dot R \tau`."""
        c, spread = plan.where(tau)
        dist, g = _away(p - c)
        r0, rdot = self.growth()
        return dist - r0[i] - spread - rdot[i] * tau, g

    def _plan_hold(self, i: int, plan: SharedPlan, p: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Vessel ``i``'s clearance of points held from ``tau`` on: to the rest of its plan and its hold."""
        a, step, spread = plan.remaining(tau)
        rx, ry = segment_residual(p[:, None, :], a[None, :, :], step[None, :, :], NUMPY)
        k = np.argmin(rx * rx + ry * ry, axis=1)  # the nearest segment of each point
        rows = np.arange(len(p))
        near, g = _away(np.column_stack([rx[rows, k], ry[rows, k]]))
        r0, rdot = self.growth()
        return near - r0[i] - spread - rdot[i] * tau, g

    def hold_distances(self, points: Any, tau: float, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Clearances and gradients of hold points (M, 2) reached ``tau`` s ahead and held from then on
        (``radius``: of a circle of ours of that radius there, as in :meth:`distances`).

        The segment is the one swept until ``tau + hold_time`` (a vessel that keeps its course
        must not run into the held vessel for that long); the margin is the one at ``tau``: the
        turn allowance covers the plan's horizon, beyond it only a straight course is covered. For a
        vessel with a shared plan: the distance to the rest of its plan and to its end (held for good,
        not only for ``hold_time``), less the margin at ``tau`` with the largest spread on that rest.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        far = np.full(len(p), tau + self.hold_time)
        d, g = self.distances(p, far)
        d = d + self.inflation(far) - self.inflation(np.full(len(p), tau))
        for i, plan in self._planned():  # a plan is followed to its end, and held there for good
            d[:, i], g[:, i] = self._plan_hold(i, plan, p, tau)
        return self._own(d, radius), g

    def hull_distances(self, hull: Hull, points: Any, headings: Any, tau: Any, hold: bool = False
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Clearances (K, n_c, n) and gradients (K, n_c, n, 2) of each of our hull's circles at poses
        ``points`` (K, 2), ``headings`` (K,), ``tau`` (K,) s ahead (:meth:`distances`), or held from
        ``tau`` (a float) on (``hold``: :meth:`hold_distances`).

        A rotation-invariant hull (the one circle) is its circle of ``r_a`` at the points
        (``n_c = 1``); else each circle, of the hull's circle radius, at its centre. A gradient is by
        the circle's centre, which is by the position at a fixed heading.
        """
        if abs(hull.enclosing - self.hull_radius) > 1e-12:
            raise ConfigError(f"hull.enclosing {hull.enclosing!r} differs from the forecast's hull_radius "
                              f"{self.hull_radius!r}", field="vessel.hull")
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        if hull.rotation_invariant:
            q, radius, n_c = p, None, 1
        else:
            q, radius, n_c = hull.centres(p, headings).reshape(-1, 2), hull.radius, hull.n
        if hold:
            d, g = self.hold_distances(q, float(tau), radius)
        else:
            d, g = self.distances(q, np.repeat(np.broadcast_to(np.asarray(tau, dtype=float), (len(p),)), n_c), radius)
        return d.reshape(len(p), n_c, -1), g.reshape(len(p), n_c, -1, 2)


def _away(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths (K,) of the offsets ``r`` (K, 2) and their unit vectors (any unit vector for a zero offset)."""
    dist = np.sqrt(np.sum(r * r, axis=-1) + 1e-24)
    return dist, np.where((dist < 1e-9)[:, None], np.array([1.0, 0.0]), r / dist[:, None])


def cover(observation: TrafficObservation, circles: int) -> TrafficObservation:
    r"""Each vessel of ``observation`` as ``circles`` hull circles (an observation of ``n * circles`` entries).

    With 3 circles, a vessel of known length :math:`L`, beam :math:`B` and heading :math:`\psi`
    becomes the circles of radius :math:`\sqrt{(L/6)^2 + (B/2)^2}` centred at
    :math:`c + s (\cos\psi, \sin\psi)`, :math:`s \in \{-L/3, 0, L/3\}`: each covers a third of
    the rectangle, so together they cover it, and across the vessel they reach
    :math:`\sqrt{(L/6)^2 + (B/2)^2}` instead of the half-diagonal. A vessel of unknown size or
    heading keeps its one circle, repeated. Each circle moves with its vessel's velocity (a turn is
    the growing margin's).
    """
    n = len(observation)
    if observation.plans is not None and observation.size is not None:  # a planned vessel is one circle
        planned = np.array([p is not None for p in observation.plans])
        size = np.where(planned[:, None], np.nan, np.asarray(observation.size, dtype=float))
        observation = dataclasses.replace(observation, size=size)
    if circles == 1 or observation.heading is None or observation.size is None or not n:
        return observation if circles == 1 else _repeat(observation, circles, np.zeros((n, circles)),
                                                         np.asarray(observation.radius, dtype=float))
    size = np.asarray(observation.size, dtype=float)
    known = np.all(np.isfinite(size), axis=1)
    L, B = np.where(known, size[:, 0], 0.0), np.where(known, size[:, 1], 0.0)
    offsets = np.outer(L / 3.0, np.linspace(-1.0, 1.0, circles)) if circles > 1 else np.zeros((n, 1))
    radius = np.where(known, np.hypot(L / (2.0 * circles), B / 2.0), observation.radius)
    return _repeat(observation, circles, offsets, radius)


def _repeat(obs: TrafficObservation, k: int, offsets: np.ndarray, radius: np.ndarray) -> TrafficObservation:
    """``obs`` with each vessel repeated ``k`` times, moved by ``offsets`` (n, k) along its heading."""
    h = np.zeros(len(obs)) if obs.heading is None else np.asarray(obs.heading, dtype=float)
    axis = np.column_stack([np.cos(h), np.sin(h)])
    pos = (np.asarray(obs.position, dtype=float)[:, None, :] + offsets[..., None] * axis[:, None, :]).reshape(-1, 2)

    def rep(a: Any) -> Any:
        return None if a is None else np.repeat(np.asarray(a), k, axis=0)

    plans = None if obs.plans is None else tuple(plan for plan in obs.plans for _ in range(k))
    return TrafficObservation(pos, rep(obs.velocity), np.repeat(radius, k), rep(obs.sigma),
                              tuple(name for name in obs.names for _ in range(k)), rep(obs.heading),
                              rep(obs.may_leave), rep(obs.size), plans)


@dataclass(frozen=True)
class TrafficModel:
    """What a controller assumes of the traffic: how many vessels, and its forecast's margins.

    Parameters
    ----------
    count : int
        Traffic vessels the controller was built for (its OCP parameters are sized by it).
    hull_radius : float
        Our hull's ``r_a`` (m).
    margin, rate, hold_time, departure : float
        See :class:`TrafficForecast` (``controller.traffic_margin``, ``traffic_rate``, ``traffic_hold``,
        ``traffic_departure``).
    circles : int
        Hull circles per vessel (:func:`cover`; ``controller.traffic_hull``): 1 (the half-diagonal's) or 3.
    """

    count: int
    hull_radius: float
    margin: float = 0.05
    rate: float = 0.05
    hold_time: float = 30.0
    departure: float = 0.4
    circles: int = 1

    @property
    def slots(self) -> int:
        """Circles the controller keeps clear of (its OCP parameters are sized by it): ``count * circles``."""
        return self.count * self.circles

    def forecast(self, observation: Any) -> TrafficForecast | None:
        """The forecast of an observation (``None`` for a controller without traffic and no observation).

        Raises
        ------
        ConfigError
            When ``observation`` is not a :class:`TrafficObservation` of :attr:`count` vessels.
        """
        if observation is None:
            if self.count:
                raise ConfigError(f"this controller was built for {self.count} traffic vessels: pass "
                                  "traffic=observe_traffic(scenario.traffic, t) to step()", field="traffic")
            return None
        if not isinstance(observation, TrafficObservation):
            raise ConfigError(f"traffic must be a TrafficObservation, got {type(observation).__name__}",
                              field="traffic")
        if len(observation) != self.count:
            raise ConfigError(f"traffic observes {len(observation)} vessels, the controller was built for "
                              f"{self.count}", field="traffic")
        _check(observation, self.count)
        if not self.count:
            return None
        return TrafficForecast(cover(observation, self.circles), self.hull_radius, self.margin, self.rate,
                               self.hold_time, self.departure)


def _check(observation: TrafficObservation, count: int) -> None:
    """A ``ConfigError`` for arrays of the wrong shape or with non-finite entries."""
    for name in ("position", "velocity"):
        a = getattr(observation, name)
        if np.shape(a) != (count, 2) or not np.all(np.isfinite(a)):
            raise ConfigError(f"traffic.{name} must be finite, shape ({count}, 2)", field=f"traffic.{name}")
    if observation.heading is not None:
        try:
            heading = np.asarray(observation.heading, dtype=float)
        except (TypeError, ValueError):
            heading = np.full(count, np.nan)
        if np.shape(heading) != (count,) or not np.all(np.abs(heading) <= MAX_HEADING):
            raise ConfigError(f"traffic.heading must be finite, within +-{MAX_HEADING:g} rad, shape ({count},)",
                              field="traffic.heading")
    if observation.may_leave is not None and (np.shape(observation.may_leave) != (count,)
                                              or np.asarray(observation.may_leave).dtype != bool):
        raise ConfigError(f"traffic.may_leave must be booleans, shape ({count},)", field="traffic.may_leave")
    plans = observation.plans
    if plans is not None and (not isinstance(plans, tuple) or len(plans) != count
                              or not all(p is None or isinstance(p, SharedPlan) for p in plans)):
        raise ConfigError(f"traffic.plans must be a tuple of {count} SharedPlan or None", field="traffic.plans")
    if observation.size is not None and (np.shape(observation.size) != (count, 2)
                                         or np.any(np.asarray(observation.size, dtype=float) <= 0.0)):
        raise ConfigError(f"traffic.size must be positive or NaN, shape ({count}, 2)", field="traffic.size")

