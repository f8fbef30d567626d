"""The filter's nominal MPC with its own weights for the arrival at the goal (``filter.arrival_Q``).

While the vessel follows its route, the nominal weighs the position far above the heading
(``filter.nominal_Q``): under a cross-flow the vessel must crab, and a heavy heading weight holds it
along the route at the cost of the position. At the goal the pose is the objective. With the
printed thrust matrix the yaw moment comes mostly from the sway thruster's lever, which also pushes
the vessel sideways, so a nominal that gives the heading up to hold the position can start a turn
it cannot stop within its horizon: under a following flow at the box's bound, the vessel then
circles its goal with its thrusters at their bounds (``docs/reliability.md``). Once the reference's
last point is within the route reference's braking distance of the goal (where its speed profile
slows down, :func:`~asv_safety.planning.braking_distance`), the nominal here switches to a second
problem, built once with the arrival weights, and keeps it until the controller is reset. A
reference that regulates to the goal (``controller.reference = "goal"``) is there from the start.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..model import NX
from .nlp import MpcResult

__all__ = ["ArrivalProblem", "ends_near"]


def ends_near(ref: np.ndarray, goal: np.ndarray, radius: float) -> bool:
    """Whether the reference ``ref`` (N+1, 6) ends within ``radius`` (m) of the goal position ``goal`` (2,)."""
    last = np.asarray(ref, dtype=float).reshape(-1, NX)[-1]
    return bool(np.hypot(*(last[:2] - goal)) <= radius)


class ArrivalProblem:
    """Two tracking problems of the same structure: ``cruise`` until the reference ends within ``radius``
    of the goal, then ``arrival`` (answers like :class:`~asv_safety.control.nlp.NlpProblem`).

    At the switch the arrival problem is seeded with the cruise problem's last answer, so its first
    solve is warm.

    Parameters
    ----------
    cruise, arrival : NlpProblem or RtiProblem
        The nominal problem with the route's weights and with the arrival's.
    goal : array_like, shape (>= 2,)
        The goal; its position is used.
    radius : float
        Where the arrival begins (m from the goal, for the reference's last point).
    """

    def __init__(self, cruise: Any, arrival: Any, goal: Any, radius: float) -> None:
        self.cruise, self.arrival = cruise, arrival
        self.goal = np.asarray(goal, dtype=float)[:2].copy()
        self.radius = float(radius)
        self.solver_name = cruise.solver_name
        self.reset()

    @property
    def layout(self) -> Any:
        """The problems' layout (the same for both)."""
        return self.cruise.layout

    @property
    def arriving(self) -> bool:
        """Whether the arrival's weights are in use."""
        return self._active is self.arrival

    def reset(self) -> None:
        """Back to the cruise weights; both problems forget their warm starts."""
        self.cruise.reset()
        self.arrival.reset()
        self._active = self.cruise
        self._last: MpcResult | None = None

    @property
    def has_warm_start(self) -> bool:
        """Whether the problem in use has a previous answer."""
        return self._active.has_warm_start

    def predicted_positions(self, x0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The problem in use's positions ``(N, 2)`` of its next starting point."""
        return self._active.predicted_positions(x0, w)

    def solve(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
              margin: np.ndarray | None = None, warm: bool = True, **options: Any) -> MpcResult:
        """One solve of the problem in use (the same parameters and result as ``NlpProblem.solve``); the
        arrival begins at the first reference that ends within ``radius`` of the goal.
        """
        if self._active is self.cruise and ends_near(ref, self.goal, self.radius):
            self._active = self.arrival
            if self._last is not None and self._last.found:
                self.arrival.seed(self._last.x, self._last.u)
        res = self._active.solve(x0, w, ref, F_prev, psi_prev, margin, warm=warm, **options)
        self._last = res
        return res
