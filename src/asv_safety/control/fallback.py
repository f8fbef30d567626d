"""The fallback ladder: the shifted previous plan, then braking; and what its input may pass through."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .._ops import NUMPY
from ..model import NU, CyberShipII, flow_in_body

if TYPE_CHECKING:
    from .base import StepInfo

__all__ = ["CERTIFIED_RUNGS", "FallbackLadder", "SafetyShield", "braking_action", "shield_answer", "through_shield"]

CERTIFIED_RUNGS = frozenset({"hard", "backup"})
"""The shield's rungs whose input a fallback applies: a new certified plan, or the last one continued."""


class SafetyShield(Protocol):
    """What a controller's fallback passes through: the safe thrust nearest a desired one."""

    def filter(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None, state_cov: Any = None,
               traffic: Any = None) -> tuple[np.ndarray, StepInfo]:
        """The safe thrust nearest ``u_desired`` (3,) or a desired sequence (k, 3), and the shield's own report."""

    def reset(self) -> None:
        """Forget the shield's memory (its stored certified plan)."""


def braking_action(model: CyberShipII, x: np.ndarray, w: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
                   gain: float = 20.0, anchor: np.ndarray | None = None, stiffness: float = 4.0) -> np.ndarray:
    r"""The documented last-resort action: hold the heading and slow down (then, with an ``anchor``, hold there).

    .. math::

        \tau = -K\nu - \tau_d(\psi, w) - k_p R(\psi)^\top (p - p_a), \qquad
        F = \mathrm{clip}(B_T^{-1}\tau, u_{min}, u_{max})

    with :math:`K = \mathrm{diag}(g, g, 0.2 g)`, :math:`g` = ``gain``: the body velocities, yaw
    rate included, are damped towards zero and the estimated flow is cancelled, so the vessel
    comes to rest where it is with its heading held. Without the position term (no ``anchor``) an
    error of the flow estimate :math:`\delta w` leaves a drift :math:`\delta w / g` that never
    stops; with it the vessel is held at :math:`p_a` to within :math:`|\delta w| / k_p`.

    Parameters
    ----------
    model : CyberShipII
    x : ndarray, shape (6,)
    w : ndarray, shape (2,)
    u_min, u_max : ndarray, shape (3,)
    gain : float
        Velocity feedback gain (N per m/s).
    anchor : ndarray, shape (2,), optional
        Where to hold (m); none: damping only.
    stiffness : float
        Position feedback gain :math:`k_p` (N/m); with ``gain`` and the vessel's inertia the hold is
        about critically damped.

    Returns
    -------
    ndarray, shape (3,)
    """
    nu = x[3:6]
    tau = -gain * nu * np.array([1.0, 1.0, 0.2]) - model.thrust_equivalent(x[2], w) @ model.B_T.T
    if anchor is not None:  # the earth-frame position error rotated into the body frame, like the flow force
        tau = tau - stiffness * np.array(flow_in_body(x[2], x[:2] - np.asarray(anchor, dtype=float), NUMPY))
    return np.clip(model.B_T_inv @ tau, u_min, u_max)


HOLD_SPEED = 0.05
"""Speed over ground (m/s) below which the ladder's braking holds its position (:class:`FallbackLadder`)."""


class FallbackLadder:
    """The shifted previous plan, then braking, then holding where the braking came to rest.

    Keeps the last input sequence that was applied from a successful solve.
    ``fallback()`` returns its next unused input while there is one, then the
    braking action (:func:`braking_action`). Once the vessel is slower than
    :data:`HOLD_SPEED`, the braking holds the position it has then (its anchor) against
    the flow, instead of drifting with the flow estimate's error; a successful solve
    (:meth:`accept`) or :meth:`reset` releases it.
    """

    def __init__(self, model: CyberShipII, u_min: np.ndarray, u_max: np.ndarray) -> None:
        self.model = model
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the recorded plan."""
        self._plan: np.ndarray | None = None
        self._age = 0
        self._anchor: np.ndarray | None = None

    @property
    def anchor(self) -> np.ndarray | None:
        """Where the braking holds the vessel (2,), or None while it only slows down (or does not brake)."""
        return None if self._anchor is None else self._anchor.copy()

    def accept(self, plan_u: np.ndarray) -> None:
        """Record a plan whose first input is being applied now."""
        self._plan = np.array(plan_u, dtype=float).reshape(-1, NU)
        self._age = 0
        self._anchor = None

    def remaining(self) -> np.ndarray:
        """The not yet applied rest of the recorded plan, shape (k, 3) (possibly empty)."""
        if self._plan is None:
            return np.zeros((0, NU))
        return self._plan[self._age + 1:].copy()

    def fallback(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str]:
        """Next input of the ladder and the rung used."""
        if self._plan is not None and self._age + 1 < len(self._plan):
            self._age += 1
            return self._plan[self._age].copy(), "shifted-plan"
        self._plan = None
        if self._anchor is None and float(np.hypot(x[3], x[4])) < HOLD_SPEED:
            self._anchor = np.array(x[:2], dtype=float)
        return braking_action(self.model, x, w, self.u_min, self.u_max, anchor=self._anchor), "brake"


def _rung(info: StepInfo) -> str:
    """The rung of the shield's own step: its fallback's, else its certificate's."""
    return info.extras.get("rung", "hard") if info.fallback is None else info.fallback.rung


def through_shield(shield: SafetyShield, x: np.ndarray, w: np.ndarray, F: np.ndarray, rung: str,
                   cov: np.ndarray | None, traffic: Any) -> tuple[np.ndarray, str, str]:
    """The ladder's input ``F`` (3,) of rung ``rung`` through ``shield``: the input to apply, its rung and what
    the shield did.

    The shield's answer replaces ``F`` (rung ``"shield"``) only when it is certified
    (:data:`CERTIFIED_RUNGS`: a new certified plan, or the last one continued). An uncertified
    answer (a relaxed plan, stopping here) can be worse than braking from a state that is already
    lost, so ``F`` is then applied as it is, with its own rung.
    """
    F_safe, info = shield.filter(x, w, F, state_cov=cov, traffic=traffic)
    own = _rung(info)
    if own not in CERTIFIED_RUNGS:
        return F, rung, f"the certificate found no certified plan ({own}): {rung} as it is"
    return np.asarray(F_safe, dtype=float), "shield", f"{rung} through the certificate ({own})"


def shield_answer(shield: SafetyShield, x: np.ndarray, w: np.ndarray, F: np.ndarray, U: np.ndarray,
                  cov: np.ndarray | None, traffic: Any) -> tuple[np.ndarray, dict[str, Any]]:
    """An optimizer's answer through ``shield`` (``controller.shield = "always"``): the input to apply and what
    the shield did (for :attr:`StepInfo.extras`).

    The answer's whole input sequence ``U`` (k, 3) is what the certificate stays closest to. Its
    input replaces the answer's first input ``F`` (3,) when it is certified (:data:`CERTIFIED_RUNGS`:
    a plan near ``U``, or, when none near it certifies, the certificate's last plan continued: the
    backup that keeps the mode recursively feasible, as in ``filter``). An uncertified answer of the
    shield (a relaxed plan, stopping here) does not replace ``F``: the optimizer's answer keeps its
    own constraints, robust in the rmpc modes (a mode without barrier rows has, at such a step,
    no guarantee from either). The shield keeps what it stored then as an uncertified plan, which
    its next step checks on the nonlinear model before applying it as it is.

    Returns
    -------
    F : ndarray, shape (3,)
        The input to apply.
    extras : dict
        ``nominal_u`` (``F``, so that a run counts the steps the shield modified, as for ``filter``)
        and ``shield_rung`` (the shield's rung).
    """
    F_safe, info = shield.filter(x, w, U, state_cov=cov, traffic=traffic)
    own = _rung(info)
    applied = np.asarray(F_safe, dtype=float) if own in CERTIFIED_RUNGS else np.asarray(F, dtype=float)
    return applied, {"nominal_u": np.asarray(F, dtype=float).copy(), "shield_rung": own}
