r"""The certificate's check of a plan on the nonlinear, saturating model.

The rows (:mod:`~asv_safety.control.rows`) are the plan linearized; where the stopping policy
saturates a thruster for long (braking a sideways drift against the flow) its true path leaves
that linear tube. So a plan is also rolled out (:class:`~.nonlinear_rollouts.VertexRollouts`)
under every corner of the flow box held constant and under its centre, through its free steps,
its stop and (``filter.settle_time``, none by default) a hold of its last point after it, and every
hull clearance is measured along those rollouts (:func:`nonlinear_clearance`), against the traffic
too over the plan's steps. ``docs/filter.md`` says what the hold after the plan checks and costs.
"""

from __future__ import annotations

import numpy as np

from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..traffic_forecast import TrafficForecast
from .nonlinear_rollouts import VertexRollouts
from .rollout import Tail

__all__ = ["check_flows", "corner_rollouts", "nonlinear_clearance", "plan_clearance", "pose_clearance",
           "settled_clearance"]


def check_flows(box: DisturbanceSet) -> np.ndarray:
    """The flows the nonlinear check holds constant (5, 2): every corner of ``box``, then its centre."""
    return np.vstack([box.vertices(), box.center[None, :]])


def corner_rollouts(rollouts: VertexRollouts, box: DisturbanceSet, x0: np.ndarray, V: np.ndarray, tail: Tail,
                    w_nom: np.ndarray | None = None) -> np.ndarray:
    """A plan's poses (5, N + M + settle, 3) on the nonlinear model under each corner of ``box`` and, last, its
    centre, with the tail's frozen feedforward (the box's centre when none is fixed yet).
    """
    flows = check_flows(box)
    return rollouts(x0, V, tail, flows, tail.w_ff if tail.w_ff is not None else box.center, w_nom)


def nonlinear_clearance(rollouts: VertexRollouts, barriers: BarrierSet, box: DisturbanceSet, x0: np.ndarray,
                        V: np.ndarray, tail: Tail, forecast: TrafficForecast | None = None,
                        w_nom: np.ndarray | None = None) -> float:
    """The least hull clearance (m) of a plan on the nonlinear model, under every corner of the box and its centre.

    The check at the plan itself, with the saturating policy and its frozen feedforward (and, with
    ancillary feedback, the free steps' feedback around their nominal under ``w_nom``), then the
    hold of its last point for the rollouts' ``settle`` steps (:func:`plan_clearance`).
    """
    if not len(barriers) and forecast is None:
        return float("inf")
    X = corner_rollouts(rollouts, box, x0, V, tail, w_nom)
    return plan_clearance(barriers, X, X.shape[1] - rollouts.settle, forecast, rollouts.dt)


def plan_clearance(barriers: BarrierSet, X: np.ndarray, K: int, forecast: TrafficForecast | None, dt: float
                   ) -> float:
    """The least hull clearance (m) of rollouts' poses ``X`` (n, K + S, 3): the plan's ``K`` steps (against the
    traffic too, :func:`pose_clearance`), then the hold that keeps its last point (:func:`settled_clearance`).

    Exact where it is negative; where the plan keeps clear, possibly a lower bound (itself
    non-negative) of its clearance: what the checks ask is whether it is above 0 or ``-RECHECK_TOL``.
    """
    least = pose_clearance(barriers, X[:, :K], forecast, dt)
    return min(least, settled_clearance(barriers, X[:, K - 1:], min(least, 0.0))) if X.shape[1] > K else least


def settled_clearance(barriers: BarrierSet, X: np.ndarray, enough: float) -> float:
    """The least hull clearance (m) of the hold after a plan, poses ``X`` (n, 1 + S, 3) from the plan's last.

    A lower bound first: every clearance is a signed distance, 1-Lipschitz in each circle's
    centre, so no pose of the hold is closer than the plan's last clearance less how far that
    circle moves from there. Only when that bound is below ``enough`` (the least clearance that
    would not change the answer) are the hold's poses measured one by one.
    """
    if not len(barriers):
        return float("inf")
    q, circles = _centres(barriers, X)  # (n, 1 + S, c, 2)
    last = barriers.distances(q[:, 0].reshape(-1, 2), circles)[0].min(axis=1).reshape(q.shape[0], -1)
    bound = float(np.min(last - np.linalg.norm(q[:, 1:] - q[:, :1], axis=-1).max(axis=1)))
    if bound >= enough:
        return bound
    return float(barriers.distances(q[:, 1:].reshape(-1, 2), circles)[0].min(initial=np.inf))


def _centres(barriers: BarrierSet, X: np.ndarray) -> tuple[np.ndarray, bool]:
    """The hull's circle centres at poses ``X`` (..., 3), shape (..., c, 2), and whether they are circles
    (else the one circle at the reference point, ``"circle"``: c = 1).
    """
    circles = not barriers.hull.rotation_invariant
    return (barriers.hull.centres(X[..., :2], X[..., 2]) if circles else X[..., None, :2]), circles


def pose_clearance(barriers: BarrierSet, X: np.ndarray, forecast: TrafficForecast | None, dt: float) -> float:
    """The least hull clearance (m) of rollouts' poses ``X`` (n, K, 3), step ``k`` at ``(k + 1) dt`` from now."""
    P = X[..., :2]
    least = float("inf")
    if len(barriers):  # the hull's circles at each pose
        q, circles = _centres(barriers, X)
        least = float(barriers.distances(q.reshape(-1, 2), circles)[0].min(initial=np.inf))
    if forecast is not None:  # each rollout's step k against the traffic k dt ahead, circle by circle
        tau = np.tile(dt * np.arange(1, P.shape[1] + 1), P.shape[0])
        d = forecast.hull_distances(barriers.hull, P.reshape(-1, 2), X[..., 2].reshape(-1), tau)[0]
        least = min(least, float(d.min(initial=np.inf)))
    return least
