r"""Traffic: other vessels moving through the channel, and what the controllers know of them.

A traffic vessel (``[[traffic]]``) moves as a deterministic function of time: it holds its
first waypoint until ``start_time``, then runs along the polyline of its ``waypoints`` at the
constant ``speed``, heading along each segment, and stops at the last waypoint. Its hull is
the circle of its half-diagonal :math:`r_t = \sqrt{l_t^2 + b_t^2}/2`, which covers its
rectangle at every heading, as our own vessel's circle :math:`r_a` covers ours.

**What a controller is told.** At every step, the traffic's current position :math:`c_0`
and velocity :math:`v_0` (:class:`TrafficObservation`, with an optional Gaussian noise),
never its waypoints. From them a :class:`TrafficForecast` bounds where the vessel can be
after :math:`\tau` seconds:

.. math::

    c(\tau) \in \mathcal{C}(\tau) = \{c_0 + s v_0 \tau : s \in [0, 1]\}
      \oplus \mathcal{B}\big(\rho_0 + \dot\rho\,\tau\big),

the segment it sweeps when it keeps its heading at any speed between a stop and its present
one (exact for a vessel that goes straight, slows down or stops), inflated by a base margin
:math:`\rho_0` (observation noise, three standard deviations) and a margin that grows at the
rate :math:`\dot\rho` (m/s) for what the segment does not cover: a turn at a waypoint, a speed
increase. The clearance of our hull to it,

.. math::

    d_t(p, \tau) = \operatorname{dist}\big(p, [c_0, c_0 + v_0 \tau]\big) - r_t - r_a
                   - \rho_0 - \dot\rho\,\tau ,

is convex in :math:`p` (the distance to a convex set), so a tangent bounds it from below, and
its square is continuously differentiable, so the DCBF condition of the OCP modes,
:math:`h(x_{k+1}, t_{k+1}) - (1-\gamma) h(x_k, t_k) \ge 0` with
:math:`h = (d_t + r_t + r_a + \rho)^2 / (r_t + r_a + \rho)^2 - 1`, is smooth enough for IPOPT.
``docs/traffic.md`` states what this covers and what it does not.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _checks as check
from ._ops import NUMPY, Ops
from .errors import ConfigError
from .limits import MAX_COORDINATE

__all__ = ["TrafficVessel", "TrafficObservation", "TrafficForecast", "traffic_poses", "observe_traffic",
           "TrafficModel", "segment_residual", "name_traffic", "check_clear_start", "traffic_clearances"]

MAX_WAYPOINTS = 1000
"""A traffic polyline has at most this many waypoints."""


@dataclass(frozen=True)
class TrafficVessel:
    """``[[traffic]]``: another vessel and its motion.

    Parameters
    ----------
    waypoints : sequence of (x, y)
        Its polyline (m), at least one point; consecutive points distinct.
    speed : float
        Constant speed along the polyline (m/s, >= 0); 0 with one waypoint.
    name : str
        A label (``traffic[i]`` by default, set by the scenario).
    length, beam : float
        Its hull (m); the paper's vessel by default.
    start_time : float
        It holds its first waypoint until then (s, >= 0).
    heading : float
        Its heading (rad) where it has a single waypoint (it then never moves).
    position_sigma, velocity_sigma : float
        Standard deviations of the observation noise (m, m/s), 0 by default.
    """

    waypoints: tuple[tuple[float, float], ...]
    speed: float = 0.0
    name: str = ""
    length: float = 1.255
    beam: float = 0.29
    start_time: float = 0.0
    heading: float = 0.0
    position_sigma: float = 0.0
    velocity_sigma: float = 0.0

    def __post_init__(self) -> None:
        pts = self.waypoints
        if not isinstance(pts, (list, tuple)) or not pts:
            raise ConfigError("traffic.waypoints must be a non-empty array of [x, y] points", field="traffic.waypoints")
        if len(pts) > MAX_WAYPOINTS:
            raise ConfigError(f"traffic.waypoints has {len(pts)} points, over the limit of {MAX_WAYPOINTS}",
                              field="traffic.waypoints")
        parsed = tuple(check.vector(f"traffic.waypoints[{i}]", p, 2, maximum=MAX_COORDINATE)
                       for i, p in enumerate(pts))
        for i in range(1, len(parsed)):
            if parsed[i] == parsed[i - 1]:
                raise ConfigError(f"traffic.waypoints[{i}] repeats the point before it", field="traffic.waypoints")
        check.set_field(self, "waypoints", parsed)
        check.set_field(self, "speed", check.nonnegative("traffic.speed", self.speed, maximum=10.0))
        if self.name != "":
            check.set_field(self, "name", check.label("traffic.name", self.name))
        for key in ("length", "beam"):
            check.set_field(self, key, check.positive(f"traffic.{key}", getattr(self, key), maximum=1000.0))
        check.set_field(self, "start_time", check.nonnegative("traffic.start_time", self.start_time))
        check.set_field(self, "heading", check.number("traffic.heading", self.heading, maximum=100.0))
        for key in ("position_sigma", "velocity_sigma"):
            check.set_field(self, key, check.nonnegative(f"traffic.{key}", getattr(self, key), maximum=100.0))

    @property
    def radius(self) -> float:
        """The hull circle's radius, its half-diagonal (m)."""
        return math.hypot(self.length, self.beam) / 2.0

    def pose(self, t: float) -> tuple[float, float, float, float, float]:
        """``(x, y, psi, vx, vy)`` at time ``t`` (s): position (m), heading (rad), velocity (m/s)."""
        pts = np.asarray(self.waypoints, dtype=float)
        if len(pts) == 1:
            return float(pts[0, 0]), float(pts[0, 1]), float(self.heading), 0.0, 0.0
        moving = t >= self.start_time and self.speed > 0.0
        s = max(0.0, t - self.start_time) * self.speed
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            seg = b - a
            length = float(np.hypot(*seg))
            u = seg / length
            psi = math.atan2(u[1], u[0])
            if s < length:
                q = a + u * s
                v = u * self.speed if moving else np.zeros(2)
                return float(q[0]), float(q[1]), psi, float(v[0]), float(v[1])
            s -= length
        return float(pts[-1, 0]), float(pts[-1, 1]), psi, 0.0, 0.0


def traffic_poses(traffic: Sequence[TrafficVessel], t: float) -> np.ndarray:
    """Every vessel's ``(x, y, psi, vx, vy)`` at ``t``, shape (n, 5)."""
    return np.array([tv.pose(t) for tv in traffic], dtype=float).reshape(-1, 5)


@dataclass(frozen=True)
class TrafficObservation:
    """What a controller is told of the traffic at one instant.

    Attributes
    ----------
    position : ndarray, shape (n, 2)
        Observed positions (m).
    velocity : ndarray, shape (n, 2)
        Observed velocities (m/s).
    radius : ndarray, shape (n,)
        Hull circles (m).
    sigma : ndarray, shape (n, 2)
        The observation noise's standard deviations (position m, velocity m/s).
    names : tuple of str
    """

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
    sigma: np.ndarray
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"TrafficObservation({len(self)} vessels)"


def observe_traffic(traffic: Sequence[TrafficVessel], t: float, rng: np.random.Generator | None = None
                    ) -> TrafficObservation:
    """The observation at ``t``: true position and velocity plus each vessel's noise (drawn from ``rng``)."""
    poses = traffic_poses(traffic, t)
    sigma = np.array([(tv.position_sigma, tv.velocity_sigma) for tv in traffic], dtype=float).reshape(-1, 2)
    pos, vel = poses[:, 0:2].copy(), poses[:, 3:5].copy()
    if rng is not None and np.any(sigma > 0.0):
        pos += rng.normal(0.0, 1.0, pos.shape) * sigma[:, 0:1]
        vel += rng.normal(0.0, 1.0, vel.shape) * sigma[:, 1:2]
    return TrafficObservation(pos, vel, np.array([tv.radius for tv in traffic], dtype=float), sigma,
                              tuple(tv.name for tv in traffic))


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
    """

    observation: TrafficObservation
    hull_radius: float
    margin: float = 0.05
    rate: float = 0.05
    hold_time: float = 30.0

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

    def inflation(self, tau: Any) -> np.ndarray:
        """``R_0 + R_dot * tau``, shape (..., n) for ``tau`` of shape (...)."""
        r0, rdot = self.growth()
        return r0 + rdot * np.asarray(tau, dtype=float)[..., None]

    def parameters(self, extra: float = 0.0) -> np.ndarray:
        """The OCP parameters of every vessel, shape (n, 7): ``(c0x, c0y, v0x, v0y, R_0 + extra, R_dot, 1)``
        (the last entry switches its rows on; ``extra``: a further margin, m).
        """
        r0, rdot = self.growth()
        obs = self.observation
        return np.column_stack([obs.position, obs.velocity, r0 + extra, rdot, np.ones(len(self))])

    def distances(self, points: Any, tau: Any) -> tuple[np.ndarray, np.ndarray]:
        """Clearances (m) and their gradients at ``points`` (K, 2), predicted ``tau`` (K,) seconds ahead.

        Returns
        -------
        d : ndarray, shape (K, n)
        grad : ndarray, shape (K, n, 2)
            Unit vectors from the nearest point of each swept segment.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        tau = np.broadcast_to(np.asarray(tau, dtype=float), (len(p),))
        c0, v0 = self.observation.position, self.observation.velocity
        rx, ry = segment_residual(p[:, None, :], c0[None, :, :], v0[None, :, :] * tau[:, None, None], NUMPY)
        r = np.stack([rx, ry], axis=-1)  # (K, n, 2)
        dist = np.sqrt(rx * rx + ry * ry + 1e-24)
        g = r / dist[..., None]
        on = dist < 1e-9  # on the swept segment: any normal of it (the direction is arbitrary there)
        if np.any(on):
            side = np.stack([-v0[:, 1], v0[:, 0]], axis=-1) + np.array([1e-12, 0.0])
            side /= np.linalg.norm(side, axis=-1, keepdims=True)
            g = np.where(on[..., None], np.broadcast_to(side[None], g.shape), g)
        return dist - self.inflation(tau), g

    def hold_distances(self, points: Any, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Clearances and gradients of hold points (M, 2) reached ``tau`` s ahead and held from then on.

        The segment is the one swept until ``tau + hold_time`` (a vessel that keeps its course
        must not run into the held vessel for that long); the margin is the one at ``tau``: the
        turn allowance covers the plan's horizon, beyond it only a straight course is covered.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        far = np.full(len(p), tau + self.hold_time)
        d, g = self.distances(p, far)
        return d + self.inflation(far) - self.inflation(np.full(len(p), tau)), g


def name_traffic(traffic: Sequence[TrafficVessel]) -> tuple[TrafficVessel, ...]:
    """The vessels with ``traffic[i]`` as the name of each unnamed one (a ``ConfigError`` for an entry
    that is not a :class:`TrafficVessel` or a name used twice).
    """
    out = []
    for i, tv in enumerate(traffic):
        if not isinstance(tv, TrafficVessel):
            raise ConfigError(f"traffic[{i}] must be a TrafficVessel, got {type(tv).__name__}", field=f"traffic[{i}]")
        out.append(tv if tv.name else dataclasses.replace(tv, name=f"traffic[{i}]"))
    names = [tv.name for tv in out]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"traffic[{i}].name {n!r} is used twice", field=f"traffic[{i}].name")
    return tuple(out)


def check_clear_start(traffic: Sequence[TrafficVessel], position: Sequence[float], hull_radius: float) -> None:
    """Refuse traffic whose hull circle overlaps ours at the start (``t = 0``): a ``ConfigError``."""
    for i, tv in enumerate(traffic):
        x, y = tv.pose(0.0)[:2]
        gap = math.hypot(x - position[0], y - position[1]) - tv.radius - hull_radius
        if gap <= 0.0:
            raise ConfigError(f"traffic[{i}] ({tv.name}) starts {-gap:.3f} m into our hull at start.pose "
                              f"(hull circles of {tv.radius:.3f} m and {hull_radius:.3f} m)", field=f"traffic[{i}]")


@dataclass(frozen=True)
class TrafficModel:
    """What a controller assumes of the traffic: how many vessels, and its forecast's margins.

    Parameters
    ----------
    count : int
        Traffic vessels the controller was built for (its OCP parameters are sized by it).
    hull_radius : float
        Our hull's ``r_a`` (m).
    margin, rate, hold_time : float
        See :class:`TrafficForecast` (``controller.traffic_margin``, ``traffic_rate``, ``traffic_hold``).
    """

    count: int
    hull_radius: float
    margin: float = 0.05
    rate: float = 0.05
    hold_time: float = 30.0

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
        for name in ("position", "velocity"):
            a = getattr(observation, name)
            if np.shape(a) != (self.count, 2) or not np.all(np.isfinite(a)):
                raise ConfigError(f"traffic.{name} must be finite, shape ({self.count}, 2)", field=f"traffic.{name}")
        if not self.count:
            return None
        return TrafficForecast(observation, self.hull_radius, self.margin, self.rate, self.hold_time)


def traffic_clearances(traffic: Sequence[TrafficVessel], centres: Any, positions: Any, hull_radius: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    r"""Our hull circle against every traffic vessel's along a trajectory.

    Parameters
    ----------
    traffic : sequence of TrafficVessel
    centres : array_like, shape (K, n, 2)
        The vessels' positions at each instant (:func:`traffic_poses`).
    positions : array_like, shape (K, 2)
        Our positions (m).
    hull_radius : float
        ``r_a`` (m).

    Returns
    -------
    h : ndarray, shape (K, n)
        :math:`\lVert p - c_j(t)\rVert^2 / (r_j + r_a)^2 - 1`, the moving obstacle's barrier.
    clearance : ndarray, shape (K, n)
        :math:`\lVert p - c_j(t)\rVert - r_j - r_a` (m): hull circle to hull circle.
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    c = np.asarray(centres, dtype=float).reshape(len(p), len(traffic), 2)
    r = np.array([tv.radius for tv in traffic]) + hull_radius
    dist = np.linalg.norm(p[:, None, :] - c, axis=-1)
    return dist**2 / r**2 - 1.0, dist - r
