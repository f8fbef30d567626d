"""``[filter]``: the settings of the ``filter`` mode's robust certificate
(:class:`~asv_safety.control.certify.RobustCbfFilter`).
"""

from __future__ import annotations

from dataclasses import dataclass

from .. import _checks as check
from ..errors import ConfigError

__all__ = ["FilterConfig"]


@dataclass(frozen=True)
class FilterConfig:
    """``[filter]``: the robust certificate of the ``filter`` mode."""

    robust: str = "tube"
    """``"tube"`` (every flow sequence in the box), ``"vertices"`` or ``"grid"`` (every constant flow of
    the box's corners or of its quantized points: the same rows)."""
    backend: str = "daqp"
    """QP solver: ``"daqp"`` (called directly), ``"qpsolvers:<name>"``, ``"osqp"``, ``"cvxpy"``, ``"cvxpy:<S>"``."""
    horizon: int | None = None
    """Free steps of the certified plan (``None``: the MPC horizon), where it may steer (sway is weak:
    a lateral correction needs the bow turned, which takes seconds); then the stopping policy."""
    backup_steps: int = 40
    """Steps of the hold policy after the free steps (the certified stop), at least."""
    backup_steps_max: int | None = None
    """The most steps of the hold policy (``None``: 100, or ``backup_steps`` if more): where the route has
    a stretch without a hold point (a narrow passage) that ``backup_steps`` cannot cross from the cruise
    speed, the stop is lengthened to the steps it takes, up to this (equal to ``backup_steps``: fixed)."""
    settle_time: float = 0.0
    """How long (s) after a plan's end its check on the nonlinear model keeps holding the hold point, under
    every corner of the box: a plan that arrives with a thruster at its bound may stray far beyond its
    linear tube once it stops (``docs/filter.md``). ``0`` (the default): the plan's steps only; 5 s
    closes the last gap of the campaigns with exact information, but costs the goal beside a bank."""
    first_step_weight: float = 10.0
    """Weight of the first input in the least-squares objective (later steps weigh 1)."""
    slack_penalty: float = 1.0e5
    """Linear and quadratic penalty on the relaxed rung's slack (m)."""
    iterations: int = 3
    """Linearize-and-solve rounds from the nominal plan (each re-linearizes at the last answer)."""
    relinearize_tol: float = 0.05
    """Skip the next round when the answer moved less than this (N) from the linearization point."""
    min_margin: float = 0.03
    """Least clearance (m) kept from every barrier, also with an exact state."""
    margin_growth: float = 0.0005
    """Clearance (m) added per prediction step: room for the linearization error, which makes the
    shifted plan feasible at the next step."""
    trust_region: float = 0.3
    """How far (m) the hold point may move per linearization."""
    input_trust: float = 1.0
    """How far (N) an input may move from its linearization point per QP: the steps the linearization
    describes well; the plan moves towards the nominal over successive steps."""

    nominal: str = "converged"
    """How the nominal tracking MPC is solved: ``"converged"`` (the SQP to convergence) or ``"rti"``
    (``rti_iterations`` Gauss-Newton steps from the shifted last answer, each a box QP, with the SQP as
    its cold start and fallback; :mod:`~asv_safety.control.rti`). The SQP stays the default: with the
    RTI and open-loop free steps the vessel came to rest in front of narrow passages it otherwise
    entered at speed; with the free steps in feedback (``ancillary``, the default) it passes them,
    but the RTI's campaigns with the feedback have not been run (``docs/reliability.md``)."""
    rti_iterations: int = 2
    """Gauss-Newton steps per control step with ``nominal = "rti"`` (a second one brings the cost from
    7e-5 to 1e-6 of the converged optimum at the median, for a tenth of a millisecond)."""
    ancillary: bool = True
    """Certify the plan's free steps in feedback around their nominal prediction, with the stopping
    policy's gains (tube MPC's ancillary law; :mod:`~asv_safety.control.ancillary`); ``False``:
    open loop, as before. The tube then contracts in the free steps too, which a slow plan through
    a narrow passage needs under the flow's corners. Its campaigns of 200 episodes per family hold
    (0 violations, 997 of 1 000 at the goal), where the open loop's last ones left five narrow
    passages unpassed (``docs/reliability.md``); it costs about 2 ms a step."""
    nominal_Q: tuple[float, ...] | None = (50.0, 50.0, 1.0, 1.0, 1.0, 1.0)
    """Stage state weight of the filter's nominal MPC (``None``: the controller's ``Q``): 25 times the
    paper's position weight keeps it within 0.2 m of the route instead of 1.5 m (``docs/filter.md``)."""
    arrival_Q: tuple[float, ...] | None = (50.0, 50.0, 50.0, 1.0, 1.0, 1.0)
    """Stage state weight of the filter's nominal MPC once its reference ends within the route
    reference's braking distance of the goal (:mod:`~asv_safety.control.arrival`); a second nominal
    problem is built with it (``None``: none, ``nominal_Q`` to the end). The heading weighted like
    the position, as in the paper's ``Q``: it settles a vessel that otherwise circles its goal under
    a following flow (``docs/filter.md``)."""

    @property
    def steps_cap(self) -> int:
        """The most stopping steps: ``backup_steps_max``, or 100 (``backup_steps`` if more) when unset."""
        return self.backup_steps_max if self.backup_steps_max is not None else max(100, self.backup_steps)

    def __post_init__(self) -> None:
        check.set_field(self, "robust", check.choice("filter.robust", self.robust, ("tube", "vertices", "grid")))
        check.set_field(self, "nominal", check.choice("filter.nominal", self.nominal, ("rti", "converged")))
        check.set_field(self, "rti_iterations", check.integer("filter.rti_iterations", self.rti_iterations, 1, 10))
        check.set_field(self, "ancillary", check.boolean("filter.ancillary", self.ancillary))
        for name in ("nominal_Q", "arrival_Q"):
            if getattr(self, name) is not None:
                d = check.vector(f"filter.{name}", getattr(self, name), 6)
                if any(v < 0.0 for v in d):
                    raise ConfigError(f"filter.{name} must be non-negative (diagonal weights)", field=f"filter.{name}")
                check.set_field(self, name, d)
        b = self.backend
        if not isinstance(b, str) or not (b in ("daqp", "cvxpy", "osqp") or b.startswith(("qpsolvers:", "cvxpy:"))):
            raise ConfigError(f"filter.backend must be 'daqp', 'cvxpy', 'cvxpy:<SOLVER>', 'osqp' or "
                              f"'qpsolvers:<name>', got {b!r}", field="filter.backend")
        if self.horizon is not None:
            check.set_field(self, "horizon", check.integer("filter.horizon", self.horizon, 1, 100))
        check.set_field(self, "backup_steps", check.integer("filter.backup_steps", self.backup_steps, 1, 200))
        if self.backup_steps_max is not None:
            check.set_field(self, "backup_steps_max",
                            check.integer("filter.backup_steps_max", self.backup_steps_max, 1, 200))
        if self.steps_cap < self.backup_steps:
            raise ConfigError(f"filter.backup_steps_max = {self.backup_steps_max} is below filter.backup_steps = "
                              f"{self.backup_steps}", field="filter.backup_steps_max")
        check.set_field(self, "settle_time", check.nonnegative("filter.settle_time", self.settle_time))
        check.set_field(self, "first_step_weight", check.positive("filter.first_step_weight", self.first_step_weight))
        check.set_field(self, "slack_penalty", check.positive("filter.slack_penalty", self.slack_penalty))
        check.set_field(self, "iterations", check.integer("filter.iterations", self.iterations, 1, 10))
        check.set_field(self, "relinearize_tol", check.nonnegative("filter.relinearize_tol", self.relinearize_tol))
        check.set_field(self, "min_margin", check.nonnegative("filter.min_margin", self.min_margin))
        check.set_field(self, "margin_growth", check.nonnegative("filter.margin_growth", self.margin_growth))
        check.set_field(self, "trust_region", check.positive("filter.trust_region", self.trust_region))
        check.set_field(self, "input_trust", check.positive("filter.input_trust", self.input_trust))
