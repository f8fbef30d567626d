"""``controller.shield = "always"``: every answer of an optimization mode passes through the certificate."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, CyberShipII, DimensionError, FallbackWarning, make_controller
from asv_safety import shield as make_shield
from asv_safety.control.fallback import CERTIFIED_RUNGS

from .conftest import no_budget


def _with(scenario, **controller):
    return scenario.replace(controller=dataclasses.replace(scenario.controller, **controller))


def test_a_desired_sequence_is_certified_and_its_safe_first_input_left_as_it_is(paper):
    calm = np.array([8.0, 2.5, 0.0, 0.1, 0.0, 0.0])  # mid-channel, slow, nothing ahead
    w = np.array([0.4, -0.3])
    guard = make_shield(paper)
    one, info_one = guard.filter(calm, w, [0.0, 1.0, 1.0])
    guard.reset()
    row, info_row = guard.filter(calm, w, [[0.0, 1.0, 1.0]])  # a one-row sequence is the held input
    np.testing.assert_allclose(row, one, atol=1e-9)
    np.testing.assert_allclose(row, [0.0, 1.0, 1.0], atol=1e-6)
    guard.reset()
    turning = np.array([[0.0, 1.0, 1.0], [0.5, 1.0, 0.5], [1.0, 0.5, 0.0]])
    F, info = guard.filter(calm, w, turning)
    np.testing.assert_allclose(F, turning[0], atol=1e-6)
    assert info.fallback is None and info.extras["nominal_source"] == "desired"
    np.testing.assert_allclose(info.extras["nominal_u"], turning[0])
    for bad in (np.zeros((0, 3)), np.zeros((2, 2)), np.zeros(4)):
        with pytest.raises(DimensionError, match="u_desired"):
            guard.filter(calm, w, bad)
    with pytest.raises(ConfigError, match="u_desired.*ragged"):
        guard.filter(calm, w, [[0.0, 1.0, 1.0], [0.0, 1.0]])


def test_shield_always_needs_the_certificate_and_a_known_value(paper):
    with pytest.raises(ConfigError, match='needs controller.fallback = "shield"') as err:
        _with(paper, shield="always", fallback="ladder")
    assert err.value.field == "controller.shield"
    with pytest.raises(ConfigError, match="controller.shield"):
        _with(paper, shield="sometimes")
    ctrl = make_controller(_with(no_budget(paper), shield="always"), "mpc")
    assert ctrl.shield_answers and ctrl.fallback_shield is not None
    assert not make_controller(_with(no_budget(paper), shield="fallback"), "mpc").shield_answers
    # by default ("auto") the reference mode's answers are certified, the paper's baselines run as they are
    assert paper.controller.shield == "auto"
    assert {m: paper.controller.shields_answers(m) for m in ("mpc", "mpc-cbf", "rmpc-hard", "rmpc-cbf")} == {
        "mpc": False, "mpc-cbf": False, "rmpc-hard": False, "rmpc-cbf": True}
    assert make_controller(no_budget(paper), "rmpc-cbf").shield_answers
    assert not _with(paper, fallback="ladder").controller.shields_answers("rmpc-cbf")


def _run(scenario, mode, x0, steps):
    """Closed loop on the exact state and flow: the least true hull clearance, and each step's report."""
    plant, flow, bs = CyberShipII(scenario.vessel), scenario.flow_field(), scenario.barrier_set()
    ctrl = make_controller(scenario, mode)
    resets = []
    if ctrl.fallback_shield is not None:  # count what forgets the shield's certified plan during the run
        real = ctrl.fallback_shield.reset
        ctrl.fallback_shield.reset = lambda: (resets.append(1), real())
    x, least, infos, applied = x0.copy(), np.inf, [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        for _ in range(steps):
            F, info = ctrl.step(x, flow(x[:2]))
            infos.append(info)
            applied.append(F)
            x = plant.step(x, F, flow(x[:2]), scenario.controller.dt)
            least = min(least, float(bs.clearances(x[:2], x[2]).min()))
    return least, infos, np.array(applied), len(resets)


def test_every_answer_of_an_mpc_without_barriers_through_the_shield_keeps_clear(paper):
    """``mpc`` has no barrier rows: past obstacle 2 it cuts into it. With ``shield = "always"``
    the same optimizer's answers, certified at every step, keep every barrier on the true trajectory,
    every applied input is certified (a new plan or the certificate's last one continued: recursive),
    and the reports say what the optimizer asked (``nominal_u``) and what the shield did."""
    x0 = np.array([13.7, 1.4, 0.19, 0.42, -0.11, 0.0])  # where the barrier-free MPC cuts past obstacle 2
    base = no_budget(paper)
    alone, _, _, _ = _run(_with(base, shield="fallback"), "mpc", x0, 40)
    assert alone < 0.0, "the barrier-free MPC must run into the obstacle for this test to mean anything"
    least, infos, applied, resets = _run(_with(base, shield="always"), "mpc", x0, 40)
    assert least >= 0.0, least
    assert resets == 0  # its certified plan is kept from one answer to the next: that is the backup
    rungs = [i.extras["shield_rung"] for i in infos]
    assert set(rungs) <= CERTIFIED_RUNGS, rungs
    asked = np.array([i.extras["nominal_u"] for i in infos])
    moved = np.abs(applied - asked).max(axis=1)
    assert moved.max() > 1.0 and (moved < 1e-6).any(), moved  # it acts, and only where it must
    assert all(i.fallback is None for i in infos)  # the optimizer solved every step: no fallback to report
