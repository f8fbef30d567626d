"""``controller.step`` at its boundary: every input checked and named; absurd estimates brake, never crash."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, DimensionError, FallbackCause, FallbackWarning, SolveStatus, limits, make_controller
from asv_safety.control import braking_action

X0 = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
W0 = np.zeros(2)


@pytest.fixture(scope="module")
def mpc(paper):
    return make_controller(paper, "mpc")


@pytest.fixture(scope="module")
def filter_(paper):
    return make_controller(paper, "filter")


BAD = {
    "numeric strings": (["0", "2", "0", "0", "0", "0"], W0, None, ConfigError, "x_hat must be an array of real numbers"
                        r" of shape \(6,\), got strings"),
    "one string": ("0.0", W0, None, ConfigError, "x_hat .* got a string"),
    "complex": (X0 + 1j, W0, None, ConfigError, "x_hat .* got complex numbers"),
    "boolean array": (np.ones(6, dtype=bool), W0, None, ConfigError, "x_hat .* got booleans"),
    "a boolean in a list": (X0, [0.0, True], None, ConfigError, "w_hat .* got booleans"),
    "object array": (X0.astype(object), W0, None, ConfigError, "x_hat .* got Python objects"),
    "None inside": ([0.0, None, 0, 0, 0, 0], W0, None, ConfigError, "x_hat .* got Python objects"),
    "masked array": (np.ma.masked_array(X0, mask=[0, 1, 0, 0, 0, 0]), W0, None, ConfigError,
                     "x_hat must be a plain array of real numbers, got a masked array"),
    "ragged": ([0.0, [1.0, 2.0], 0, 0, 0, 0], W0, None, ConfigError, "x_hat .* got a ragged sequence"),
    "a dict": (X0, {"x": 1.0}, None, ConfigError, "w_hat .* got Python objects"),
    "wrong shape": (X0[:5], W0, None, DimensionError, r"x_hat must have shape \(6,\), got \(5,\)"),
    "NaN": (X0, [0.0, np.nan], None, ConfigError, r"w_hat\[1\] must be finite"),
    "inf": (np.r_[X0[:5], np.inf], W0, None, ConfigError, r"x_hat\[5\] must be finite"),
    "covariance of strings": (X0, W0, [["1", "0"], ["0", "1"]], ConfigError, "position_cov .* got strings"),
    "covariance of shape (3, 3)": (X0, W0, np.eye(3), DimensionError, "position_cov must have shape"),
    "asymmetric covariance": (X0, W0, [[1.0, 0.5], [0.0, 1.0]], ConfigError, "position_cov must be symmetric"),
    "negative definite covariance": (X0, W0, -np.eye(2), ConfigError,
                                     "position_cov must be positive semi-definite, got an eigenvalue of -1"),
    "indefinite covariance": (X0, W0, [[1.0, 2.0], [2.0, 1.0]], ConfigError, "positive semi-definite"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_step_input_is_refused_naming_the_argument(case, mpc):
    x, w, cov, error, match = BAD[case]
    with pytest.raises(error, match=match) as exc:
        mpc.step(x, w, cov)
    assert len(str(exc.value).splitlines()) == 1
    if error is ConfigError:
        assert exc.value.field in ("x_hat", "w_hat", "position_cov")


def test_covariances_within_the_tolerance_are_accepted(mpc):
    eps = 1e-12
    for cov in ([[0.01, eps], [0.0, 0.01]], [[1.0, 1.0], [1.0, 1.0]], [[0.0, 0.0], [0.0, -eps]], np.zeros((2, 2))):
        F, info = mpc.step(X0, W0, cov)
        assert info.fallback is None and np.all(np.isfinite(F))
    # integer input and NumPy float32 are real numbers too
    F, info = mpc.step([0, 2, 0, 0, 0, 0], np.zeros(2, dtype=np.float32))
    assert info.fallback is None


ABSURD = {
    "50 m/s": (np.r_[X0[:3], 50.0, 0.0, 0.0], W0, r"x_hat\[3\] = 50 is beyond the plausible 20"),
    "1e300 m": (np.r_[1e300, X0[1:]], W0, r"x_hat\[0\] = 1e\+300 is beyond the plausible 1e\+06"),
    "heading 1e5": (np.r_[X0[:2], 1e5, 0.0, 0.0, 0.0], W0, r"x_hat\[2\]"),
    "flow 1e6 N": (X0, np.array([1e6, 0.0]), r"w_hat\[0\] = 1e\+06 N is beyond the plausible 80 N"),
    "5 m/s surge": (np.r_[X0[:3], 5.0, 0.0, 0.0], W0, r"body velocity \[5.0, 0.0, 0.0\] is beyond what the vessel "
                    "can reach"),
}


@pytest.mark.parametrize("mode", ["mpc", "filter"])
@pytest.mark.parametrize("case", sorted(ABSURD))
def test_an_absurd_estimate_brakes_with_a_warning(case, mode, mpc, filter_):
    ctrl = mpc if mode == "mpc" else filter_
    x, w, match = ABSURD[case]
    with pytest.warns(FallbackWarning, match=f"{mode}: fell back to brake \\(implausible_input: " + match):
        F, info = ctrl.step(x, w)
    assert info.fallback.rung == "brake" and info.fallback.cause is FallbackCause.IMPLAUSIBLE_INPUT
    assert info.status is SolveStatus.SKIPPED
    bounds = np.array([limits.MAX_POSITION] * 2 + [limits.MAX_HEADING] + [limits.MAX_SPEED] * 2
                      + [limits.MAX_YAW_RATE])
    expected = braking_action(ctrl.model, np.clip(x, -bounds, bounds), np.clip(w, -80.0, 80.0), ctrl.u_min,
                              ctrl.u_max)
    np.testing.assert_array_equal(F, expected)
    assert np.all(np.isfinite(F)) and np.all(F >= ctrl.u_min) and np.all(F <= ctrl.u_max)
    # the next plausible estimate is planned normally again
    with warnings.catch_warnings():
        warnings.simplefilter("error", FallbackWarning)
        F, info = ctrl.step(X0, W0)
    assert info.fallback is None


def test_the_rmpc_brakes_on_an_absurd_estimate_too(paper):
    ctrl = make_controller(paper, "rmpc-cbf")
    with pytest.warns(FallbackWarning, match="implausible_input"):
        F, info = ctrl.step(np.r_[X0[:3], 19.0, 0.0, 0.0], W0)
    assert info.fallback.cause is FallbackCause.IMPLAUSIBLE_INPUT and np.all(np.isfinite(F))


def test_the_plausibility_bounds_leave_the_reachable_speeds_alone(paper):
    # CyberShip II at full thrust tops out near 1 m/s in surge: four times that is still planned
    ctrl = make_controller(paper, "filter")
    with warnings.catch_warnings():
        warnings.simplefilter("error", FallbackWarning)
        for state in (np.r_[X0[:3], 3.0, 0.0, 0.0], np.r_[X0[:3], 0.5, 1.5, 2.0], np.r_[X0[:5], 9.0]):
            F, info = ctrl.step(state, np.array([5.0, -5.0]))
            assert info.fallback is None and info.status is not SolveStatus.SKIPPED
