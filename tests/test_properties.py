"""Property tests over random scenarios and short horizons (hypothesis)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asv_safety import BarrierSet, Border, CircleObstacle, CyberShipII, DisturbanceSet
from asv_safety.control import ControllerConfig, FilterConfig, RobustCbfFilter

MODEL = CyberShipII()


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
    bound = draw(st.floats(0.0, 1.5))
    x = np.array([draw(st.floats(0.0, 14.0)), draw(st.floats(0.7, width - 0.7)), draw(st.floats(-1.0, 1.0)),
                  draw(st.floats(0.0, 1.0)), draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.3, 0.3))])
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    U = rng.uniform(-8, 8, (N, 3))
    w = rng.uniform(-bound, bound, 2)
    return bs, N, robust, bound, x, U, w


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_filter_output_is_bounded_finite_and_certified_when_slack_free(inst):
    bs, N, robust, bound, x, U, w = inst
    flt = RobustCbfFilter(MODEL, bs, DisturbanceSet.symmetric(bound, 5), ControllerConfig(horizon=N),
                          FilterConfig(robust=robust))
    res = flt.certify(x, U, w)
    assert np.all(np.isfinite(res.u))
    assert np.all(res.u >= -8.0 - 1e-9) and np.all(res.u <= 8.0 + 1e-9)
    if res.found and res.slack_max <= 1e-9:
        # recompute the rows where the filter last linearized; the answer must satisfy all of them
        JU, b, _ = flt.rows(x, res.u_linearization, w)
        assert np.all(JU @ res.u.ravel() - b >= -1e-6 * (1 + np.abs(b)))
