r"""Traffic: other vessels moving through the channel, and what the controllers know of them.

A traffic vessel (``[[traffic]]``) moves as a deterministic function of time: it holds its
first waypoint until ``start_time``, then runs along the polyline of its ``waypoints`` at the
constant ``speed``, heading along each segment, and stops at the last waypoint. Its hull is
the circle of its half-diagonal :math:`r_t = \sqrt{l_t^2 + b_t^2}/2`, which covers its
rectangle at every heading, as our own vessel's circle :math:`r_a` covers ours.

**What a controller is told.** At every step, the traffic's current position, velocity and
heading (:class:`TrafficObservation`, with an optional Gaussian noise), never its waypoints;
:mod:`asv_safety.traffic_forecast` bounds from them where each vessel can be later on.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _checks as check
from .errors import ConfigError
from .hull import Hull
from .limits import MAX_COORDINATE

__all__ = ["TrafficVessel", "TrafficObservation", "SharedPlan", "traffic_poses", "observe_traffic",
           "name_traffic", "check_clear_start", "traffic_clearances"]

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

    def moored(self, t: float) -> bool:
        """Whether it is moored at ``t`` (it will not move again): a single waypoint, no speed, or past its
        last waypoint. Its observation says so, as a vessel's navigational status does; a vessel waiting
        for its ``start_time`` is under way.
        """
        if len(self.waypoints) == 1 or self.speed <= 0.0:
            return True
        pts = np.asarray(self.waypoints, dtype=float)
        length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
        return t >= self.start_time + length / self.speed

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
class SharedPlan:
    r"""A vessel's own plan, broadcast: where its rollout puts it, and the spread around it.

    The plan's points :math:`c_j` are the vessel's positions :math:`j\,\Delta t` after the plan was
    made, :math:`j = 0 \dots K`, in its rollout under the centre of its disturbance set; it ends at
    rest, and the vessel holds its last point from then on. :math:`s_j` is the farthest of its
    rollouts under the set's corners from :math:`c_j`. That the vessel stays within :math:`s_j` of
    :math:`c_j` is an assumption (constant flows at the corners bound the others, the estimate is
    exact), not a property. Between two points the position is interpolated linearly and the spread
    is the larger of the two.

    Attributes
    ----------
    dt : float
        :math:`\Delta t` (s).
    points : ndarray, shape (K+1, 2)
        :math:`c_j` (m).
    spread : ndarray, shape (K+1,)
        :math:`s_j` (m).
    age : float
        How long before the observation the plan was made (s).
    """

    dt: float
    points: np.ndarray
    spread: np.ndarray
    age: float = 0.0

    def __post_init__(self) -> None:
        check.positive("traffic.plans.dt", self.dt)
        check.nonnegative("traffic.plans.age", self.age)
        p, s = np.asarray(self.points, dtype=float), np.asarray(self.spread, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 1 or s.shape != (len(p),) or not np.all(np.isfinite(p)) \
                or not np.all(np.isfinite(s)) or np.any(s < 0.0):
            raise ConfigError("a shared plan has points (K+1, 2) and spreads (K+1,) >= 0, all finite",
                              field="traffic.plans")
        check.set_field(self, "points", p)
        check.set_field(self, "spread", s)

    def aged(self, seconds: float) -> SharedPlan:
        """The same plan, ``seconds`` older."""
        return dataclasses.replace(self, age=self.age + seconds)

    def where(self, tau: Any) -> tuple[np.ndarray, np.ndarray]:
        """Centres (..., 2) and spreads (...) ``tau`` (...) seconds after the observation (held at the end)."""
        j = np.clip((self.age + np.asarray(tau, dtype=float)) / self.dt, 0.0, len(self.points) - 1.0)
        lo = np.minimum(np.floor(j + 1e-9).astype(int), len(self.points) - 1)  # a sample time is its own point
        hi = np.minimum(lo + 1, len(self.points) - 1)
        f = np.maximum(j - lo, 0.0)
        c = (1.0 - f)[..., None] * self.points[lo] + f[..., None] * self.points[hi]
        s = np.where(f <= 1e-9, self.spread[lo], np.maximum(self.spread[lo], self.spread[hi]))
        return c, s

    def remaining(self, tau: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The path from ``tau`` s after the observation to the end: segment starts (n_seg, 2) and steps
        (n_seg, 2) (m), and the largest spread on it (m). A plan already at its end gives one segment of
        length zero.
        """
        c, _ = self.where(tau)
        j = int(np.clip(np.floor((self.age + tau) / self.dt + 1e-9), 0, len(self.points) - 1))
        path = np.vstack([c[None, :], self.points[j + 1:]])
        if len(path) == 1:
            path = np.vstack([path, path])
        return path[:-1], np.diff(path, axis=0), float(self.spread[j:].max())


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
    heading : ndarray, shape (n,), optional
        Observed headings (rad). A vessel at rest that may leave is forecast to leave along its
        heading at the controller's departure speed; without headings, every vessel at rest stays.
    may_leave : ndarray of bool, shape (n,), optional
        Whether a vessel at rest may leave at any moment (by default all): false for a moored vessel
        and for a member of our fleet, which keeps clear of us itself when it leaves.
    size : ndarray, shape (n, 2), optional
        Each vessel's length and beam (m; NaN where unknown): with them and the heading a controller
        may cover the hull by several circles (``controller.traffic_hull``) instead of ``radius``.
    plans : tuple of (SharedPlan or None), optional
        A vessel's broadcast plan (a member of our fleet in ``filter`` mode, ``controller.share_plans``):
        the forecast's clearances then follow the plan instead of the straight course. ``velocity``,
        ``heading`` and ``may_leave`` still serve the nominal MPC's proposal and the give-way reference's
        tests (an oncoming vessel, a vessel that cannot move). A planned vessel is one circle.
    """

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
    sigma: np.ndarray
    names: tuple[str, ...]
    heading: np.ndarray | None = None
    may_leave: np.ndarray | None = None
    size: np.ndarray | None = None
    plans: tuple[SharedPlan | None, ...] | None = None

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"TrafficObservation({len(self)} vessels)"


def observe_traffic(traffic: Sequence[TrafficVessel], t: float, rng: np.random.Generator | None = None
                    ) -> TrafficObservation:
    """The observation at ``t``: true position and velocity plus each vessel's noise (drawn from ``rng``),
    and the heading, exact; a moored vessel (:meth:`TrafficVessel.moored`) may not leave, as its navigational
    status says.
    """
    poses = traffic_poses(traffic, t)
    sigma = np.array([(tv.position_sigma, tv.velocity_sigma) for tv in traffic], dtype=float).reshape(-1, 2)
    pos, vel = poses[:, 0:2].copy(), poses[:, 3:5].copy()
    if rng is not None and np.any(sigma > 0.0):
        pos += rng.normal(0.0, 1.0, pos.shape) * sigma[:, 0:1]
        vel += rng.normal(0.0, 1.0, vel.shape) * sigma[:, 1:2]
    may_leave = np.array([not tv.moored(t) for tv in traffic], dtype=bool)
    size = np.array([(tv.length, tv.beam) for tv in traffic], dtype=float).reshape(-1, 2)
    return TrafficObservation(pos, vel, np.array([tv.radius for tv in traffic], dtype=float), sigma,
                              tuple(tv.name for tv in traffic), poses[:, 2].copy(), may_leave, size)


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


def traffic_clearances(traffic: Sequence[TrafficVessel], poses: Any, positions: Any, hull_radius: float,
                       hull: Hull | None = None, headings: Any = None) -> tuple[np.ndarray, np.ndarray]:
    r"""Our hull against every traffic vessel's hull rectangle along a trajectory.

    Whatever a controller assumed of the traffic's hull: the distance :math:`d_j` from our
    circle's centre :math:`p` to vessel :math:`j`'s rectangle (``length`` by ``beam``, centred at
    :math:`c_j(t)`, along its heading), less our circle's radius :math:`r_a`. With a ``hull``
    (:mod:`~asv_safety.hull`) of several circles and our ``headings``, also the least over those
    circles, each from its centre, as the barriers' clearances are measured, and the larger of the
    two: each model covers our hull, so each is a lower bound of the distance between the two hulls.
    The circles are the closer cover across the beam; the enclosing circle is at bow and stern,
    where the end circles reach 3 cm beyond it (for CyberShip II).

    Parameters
    ----------
    traffic : sequence of TrafficVessel
    poses : array_like, shape (K, n, 3) or more columns
        The vessels' ``(x, y, psi, ...)`` at each instant (:func:`traffic_poses`).
    positions : array_like, shape (K, 2)
        Our positions (m).
    hull_radius : float
        ``r_a`` (m), the enclosing circle's radius.
    hull : Hull, optional
        Our hull's circles (with ``headings``; a rotation-invariant hull is the one circle of ``hull_radius``).
    headings : array_like, shape (K,), optional
        Our headings (rad).

    Returns
    -------
    h : ndarray, shape (K, n)
        :math:`d_j^2 / r^2 - 1`, the moving obstacle's barrier (non-negative when clear), with
        :math:`r` the circle's radius, of the model with the larger clearance.
    clearance : ndarray, shape (K, n)
        :math:`d_j - r` (m): our hull to its rectangle.
    """
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    if not len(traffic):
        return np.zeros((len(p), 0)), np.zeros((len(p), 0))
    q = np.asarray(poses, dtype=float).reshape(len(p), len(traffic), -1)
    half = np.array([(tv.length / 2.0, tv.beam / 2.0) for tv in traffic], dtype=float).reshape(-1, 2)

    def model(centres: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
        e = centres[:, :, None, :] - q[:, None, :, 0:2]  # (K, n_c, n, 2)
        c, s = np.cos(q[:, None, :, 2]), np.sin(q[:, None, :, 2])
        body = np.stack([c * e[..., 0] + s * e[..., 1], -s * e[..., 0] + c * e[..., 1]], axis=-1)
        dist = np.linalg.norm(np.maximum(np.abs(body) - half[None, None, :, :], 0.0), axis=-1).min(axis=1)
        return dist**2 / r**2 - 1.0, dist - r

    h, d = model(p[:, None, :], hull_radius)
    if hull is not None and headings is not None and not hull.rotation_invariant:
        h_c, d_c = model(hull.centres(p, headings), hull.radius)
        h, d = np.where(d_c > d, h_c, h), np.maximum(d, d_c)
    return h, d
