"""What one certification returns (:class:`FilterResult`) and what it works with on the way."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..traffic_forecast import TrafficForecast
from .base import SolveStatus
from .qp import QpProblem, QpSolution
from .rollout import Linearization, Tail
from .rows import KINDS, RowSet

__all__ = ["FilterResult", "binding_row"]


@dataclass(frozen=True)
class FilterResult:
    """Result of :meth:`RobustCbfFilter.certify` (always returned).

    Attributes
    ----------
    u : ndarray, shape (N, 3)
        Certified free inputs (the nominal ones when ``rung`` is ``"failed"``).
    u_tail : ndarray, shape (M, 3)
        The hold policy's inputs along the certified prediction.
    p_star : ndarray, shape (2,)
        The certified hold point.
    tail : Tail
        The certified stopping reference (ending at ``p_star``).
    x : ndarray, shape (K+1, 6)
        The certified prediction (nominal flow).
    u_nominal : ndarray, shape (N, 3)
    status : SolveStatus
    rung : str
        ``"hard"``, ``"relaxed"`` (a QP answer) or ``"failed"`` (none).
    detail : str
        The backend's words when it failed.
    slack : float
        Clearance given up on the relaxed rung (m), 0 on the hard one.
    binding, binding_kind : str or None
        Barrier and kind (``"barrier"`` or ``"terminal"``: a hold row) of the tightest row.
    binding_step : int
    binding_vertex : int or None
        Worst flow point of that row (``vertices``/``grid``).
    binding_residual : float
        ``a z + s - b`` of that row (0 when active).
    soft_slack : dict
        Largest slack (m, or m/s for ``"terminal"``) the answer uses on each kind of soft row:
        ``"free"`` (the later free steps), ``"stop"`` (the stopping plan), ``"terminal"``.
    rows : RowSet
        The rows of the last linearization.
    u_linearization : ndarray, shape (N, 3)
    iterations : int
    qp : QpProblem or None
    solution : QpSolution or None
    data_time, solve_time : float
        Seconds in the prediction and rows, and in the solver(s).
    linear_only : bool
        A hard answer certified for its linear rows alone: the shifted certified plan as it is, which
        held on the nonlinear model when it was certified, one step before.
    """

    u: np.ndarray
    u_tail: np.ndarray
    p_star: np.ndarray
    tail: Tail
    x: np.ndarray
    u_nominal: np.ndarray
    status: SolveStatus
    rung: str
    detail: str
    slack: float
    binding: str | None
    binding_kind: str | None
    binding_step: int
    binding_vertex: int | None
    binding_residual: float
    soft_slack: dict[str, float]
    rows: RowSet
    u_linearization: np.ndarray
    iterations: int
    qp: QpProblem | None
    solution: QpSolution | None
    data_time: float
    solve_time: float
    linear_only: bool = False

    @property
    def found(self) -> bool:
        """A QP answer (hard or relaxed) is present."""
        return self.rung in ("hard", "relaxed")

    @property
    def slack_max(self) -> float:
        """Clearance given up (m)."""
        return self.slack

    @property
    def modified(self) -> float:
        """``max |U - U_nominal|``."""
        return float(np.max(np.abs(self.u - self.u_nominal), initial=0.0))


@dataclass
class Step:
    """What one certification works with."""

    x: np.ndarray
    U_nom: np.ndarray
    w_hat: np.ndarray
    margin: np.ndarray
    cov: np.ndarray | None
    times: list[float]
    forecast: TrafficForecast | None = None


@dataclass
class Try:
    """A point tried: its linearization, its rows, how much it violates them, the QP solved there."""

    z: np.ndarray
    tail: Tail
    lin: Linearization
    rows: RowSet
    violation: float
    qp: QpProblem | None = None
    sol: QpSolution | None = None
    rung: str = ""
    everything: float = 0.0


def binding_row(rows: RowSet, z: np.ndarray, slack: float, names: list[str]
                ) -> tuple[str | None, str | None, int, int | None, float]:
    """The tightest row at ``z``: its barrier's name, kind, step, flow point and residual ``a z + s - b``."""
    if not len(rows.b):
        return None, None, -1, None, float("nan")
    r = rows.A @ z + slack - rows.b
    j = int(np.argmin(r))
    bi = int(rows.barrier[j])
    vertex = None if rows.vertex is None else int(rows.vertex[j])
    return (names[bi] if bi >= 0 else "terminal"), KINDS[int(rows.kind[j])], int(rows.step[j]), vertex, float(r[j])
