"""Property tests over random scenarios and short horizons (hypothesis)."""

from __future__ import annotations

import functools

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asv_safety import BarrierSet, Border, CircleObstacle, CyberShipII, DisturbanceSet
from asv_safety.control import ControllerConfig, FilterConfig, RobustCbfFilter
from asv_safety.control.terminal import TerminalSet

MODEL = CyberShipII()
BOUNDS = (0.0, 0.5, 1.0)
"""Flow bounds drawn: a few, since each needs its own terminal set (whose calibration simulates the hold)."""


@functools.cache
def _terminal(bound: float) -> TerminalSet:
    """One terminal set per flow bound (its calibration simulates the hold; the barriers do not enter)."""
    flt = RobustCbfFilter(MODEL, BarrierSet([], [], MODEL.params.hull_radius, 0.1, 0.1),
                          DisturbanceSet.symmetric(bound, 5), ControllerConfig(horizon=2))
    return flt.terminal


@st.composite
def instances(draw):
    width = draw(st.floats(3.5, 6.0))
    n_obs = draw(st.integers(0, 3))
    obstacles = [CircleObstacle((draw(st.floats(2.0, 12.0)), draw(st.floats(0.5, width - 0.5))),
                                draw(st.floats(0.2, 0.6))) for _ in range(n_obs)]
    bs = BarrierSet(obstacles, [Border(0.0, 1.0, 0.0), Border(0.0, -1.0, width)], MODEL.params.hull_radius,
                    draw(st.floats(0.05, 1.0)), draw(st.floats(0.05, 1.0)))
    N = draw(st.integers(2, 5))
    robust = draw(st.sampled_from(["vertices", "tube"]))
    bound = draw(st.sampled_from(BOUNDS))
    x = np.array([draw(st.floats(0.0, 14.0)), draw(st.floats(0.7, width - 0.7)), draw(st.floats(-1.0, 1.0)),
                  draw(st.floats(0.0, 1.0)), draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.3, 0.3))])
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    U = rng.uniform(-8, 8, (N, 3))
    w = rng.uniform(-bound, bound, 2)
    return bs, N, robust, bound, x, U, w


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_certificate_output_is_bounded_finite_and_certified_when_hard(inst):
    bs, N, robust, bound, x, U, w = inst
    flt = RobustCbfFilter(MODEL, bs, DisturbanceSet.symmetric(bound, 5), ControllerConfig(horizon=N),
                          FilterConfig(robust=robust, backup_steps=30), terminal=_terminal(bound))
    res = flt.certify(x, U, w)
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.u_tail))
    assert np.all(res.u >= -8.0 - 1e-9) and np.all(res.u <= 8.0 + 1e-9)
    if res.rung == "hard":
        # recompute the rows at the answer itself: a certified plan keeps its first step exactly and
        # the rest of it to within the linearization tolerance
        lin = flt.linearize(x, res.u, res.p_star, w, res.tail)
        rows = flt.rows(lin, w, np.full(len(bs), flt.settings.min_margin), None)
        r = rows.A @ np.concatenate([res.u.ravel(), res.p_star]) - rows.b
        first = (rows.step == 1) & (rows.kind == 0)
        assert np.all(r[first] >= -1e-6) and np.all(r >= -1e-2 - 1e-9)
