r"""Ancillary feedback in the certified plan's free steps (an option, ``filter.ancillary``).

By default the free steps of a certified plan are open loop: the flow's error acts on the
vessel for the whole free horizon unanswered, and in a narrow passage the nonlinear check
of a slow plan fails by up to a metre (``docs/reliability.md``). With this option the free
steps are in feedback around the plan's own nominal prediction :math:`\bar x_k` (the
states the inputs :math:`v_k` give under the flow estimate), as in tube MPC:

.. math::

    u_k = \operatorname{sat}\big(v_k + \kappa(x_k, \bar x_k)\big), \qquad
    \kappa(x, \bar x) = \pi_s(x; r(\bar x)) - \pi_s(\bar x; r(\bar x)),

with :math:`\pi_s` the stopping policy's unsaturated law
(:meth:`~asv_safety.control.hold.HoldLaw.track`, its gains) and :math:`r(\bar x)` the
reference at rest in :math:`\bar x`'s position, velocity and heading:
:math:`\kappa(\bar x, \bar x) = 0`, so the nominal plan is unchanged, and a deviation
is answered with the stopping policy's position, velocity and heading gains. At the
linearization (the nominal flow) the prediction equals its nominal, so the sensitivities
to the inputs stay those of the open loop while those to the flows and to the initial
state are closed loop (:class:`~asv_safety.control.rollout.Prediction`).

A plan certified so is continued as certified: its next inputs are
:func:`continued`, the policy rolled out from where the vessel is, around the
plan's own nominal.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .._ops import NUMPY, Ops
from .hold import HoldLaw

if TYPE_CHECKING:
    from .rollout import Tail

__all__ = ["continued", "fed", "feedback", "policy_poses", "reference_at"]


def reference_at(xbar: Any, ops: Ops = NUMPY) -> Any:
    r"""The policy's reference (7,) at a state :math:`\bar x` (6,): its position, earth-frame velocity and
    heading, no acceleration.
    """
    get = ops.get
    psi, u, v = get(xbar, 2), get(xbar, 3), get(xbar, 4)
    c, s = ops.cos(psi), ops.sin(psi)
    return ops.stack([get(xbar, 0), get(xbar, 1), c * u - s * v, s * u + c * v, psi, 0.0 * psi, 0.0 * psi])


def feedback(law: HoldLaw, x: Any, xbar: Any, ops: Ops = NUMPY) -> Any:
    r""":math:`\kappa(x, \bar x)` (3,): the thrust that answers the deviation of ``x`` from ``xbar`` (zero at
    ``x = xbar``).
    """
    ref = reference_at(xbar, ops)
    return law.track(x, ref, ops, smooth=True) - law.track(xbar, ref, ops, smooth=True)


def fed(law: HoldLaw, x: np.ndarray, v: np.ndarray, xbar: np.ndarray) -> np.ndarray:
    r"""A free step's input in feedback: :math:`\operatorname{sat}(v + \kappa(x, \bar x))` (3,)."""
    return np.clip(v + feedback(law, x, xbar), law.u_min, law.u_max)


def continued(law: HoldLaw, step: Any, x: np.ndarray, V: np.ndarray, Xbar: np.ndarray, w: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    r"""The inputs (n, 3) a plan in feedback applies from ``x`` under the flow ``w``.

    Parameters
    ----------
    law : HoldLaw
    step : callable
        ``step(x, u, w) -> x+``, the model's step.
    x : ndarray, shape (6,)
        Where the vessel is.
    V, Xbar : ndarray, shape (n, 3) and (n, 6)
        The plan's remaining feedforward inputs and the nominal states they start from.
    w : ndarray, shape (2,)

    Returns
    -------
    U : ndarray, shape (n, 3)
        :math:`\operatorname{sat}(v_k + \kappa(x_k, \bar x_k))` along the rollout: a plan of
        feedforward inputs whose own nominal, from ``x``, is the policy's path.
    x_n : ndarray, shape (6,)
        Where they end.
    """
    out = np.empty_like(np.asarray(V, dtype=float))
    xk = np.asarray(x, dtype=float)
    for k in range(len(out)):
        out[k] = fed(law, xk, V[k], Xbar[k])
        xk = step(xk, out[k], w)
    return out, xk


def policy_poses(law: HoldLaw, step: Any, x: np.ndarray, V: np.ndarray, Xbar: np.ndarray | None, tail: Tail,
                 age: int, flows: np.ndarray, w_ff: np.ndarray, settle: int = 0) -> tuple[np.ndarray, np.ndarray]:
    r"""A certified plan's policy continued ``age`` steps after it was made, from ``x`` under each flow.

    The plan's own feedback policy, not a new plan of feedforward inputs: its free steps
    :math:`k = age .. N-1` apply :math:`\operatorname{sat}(v_k + \kappa(x_k, \bar x_k))` around the nominal
    it was certified with (``Xbar`` (N+1, 6); open loop :math:`v_k` without one), then its stopping
    policy tracks every point of ``tail`` with the feedforward ``w_ff``, then holds the last one for the
    ``age`` steps that keep the length ``N + M``, and ``settle`` more (the hold the certificate checked).
    A shifted plan (:func:`continued`, then the stopping policy's first input as a free step) is the
    same policy to first order only: where the stopping policy saturates, its first step held as a
    feedforward input can lose centimetres the policy keeps.

    Parameters
    ----------
    law, step : HoldLaw and callable
        As for :func:`continued`.
    x : ndarray, shape (6,)
        The state the rollouts start from.
    V : ndarray, shape (N, 3)
        The plan's free feedforward inputs.
    Xbar : ndarray, shape (N+1, 6) or None
        Their nominal, with ancillary feedback.
    tail : Tail
        The stopping reference (M points).
    age : int
        Steps since the plan was made (``>= 0``; beyond ``N`` the policy is in its stopping part).
    flows : ndarray, shape (n_flows, 2)
        Each rollout's constant flow.
    w_ff : ndarray, shape (2,)
        The stopping policy's feedforward flow.

    Returns
    -------
    poses : ndarray, shape (n_flows, N + M + settle, 3)
    u0 : ndarray, shape (3,)
        The policy's input at ``x`` (the same for every flow).
    """
    refs = [*tail.ref, *[tail.ref[-1]] * (age + settle)]
    poses = np.empty((len(flows), len(V) - age + len(refs), 3))
    u0 = None
    for i, wf in enumerate(np.asarray(flows, dtype=float)):
        xk = np.asarray(x, dtype=float)
        for j in range(poses.shape[1]):
            k = age + j
            if k < len(V):
                u = V[k] if Xbar is None else fed(law, xk, V[k], Xbar[k])
            else:
                u = law.track(xk, refs[k - len(V)], w_ff=w_ff)
            u0 = np.asarray(u, dtype=float).copy() if u0 is None else u0
            xk = step(xk, u, wf)
            poses[i, j] = xk[:3]
    return poses, u0
