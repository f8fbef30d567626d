r"""A scenario's channel as a gymnasium environment, optionally shielded.

One step is one control period ``dt`` of the scenario:

- **action**: the thrust ``F = [f1, f2, f3]`` (N), a ``Box`` between the controller's
  ``u_min`` and ``u_max`` (actions outside are clipped);
- **observation**: ``[x_hat (6), w_hat (2)]``, the scenario's estimate (the EKF on its
  sensors, or the truth when ``estimator.enabled = false``); the policy never sees the plant;
- **reward**: the progress along the planned route (m), minus ``1e-3 |F|^2 dt``, minus
  ``10`` times the constraint violation (m), plus ``10`` on reaching the goal;
- **terminated**: the goal is reached, or (with ``terminate_on_violation``) a barrier is violated;
  **truncated**: ``t_max`` has passed.

``info`` holds ``"clearance"`` (the least hull clearance in metres over every barrier,
negative when overlapping), ``"clearances"`` (per barrier, obstacles then banks),
``"constraint_violation"`` (``max(0, -clearance)``, m), ``"applied_action"`` (the thrust
actually applied), ``"position_cov"`` and, shielded, ``"shield"``: the shield's status, slack,
how far it moved the action (``modified``, N) and its fallback rung (``""`` when none). The
shield's full step report, timings included, is ``env.last_shield_info`` (``info`` stays
deterministic for a given seed, as gymnasium's checker requires).

With ``shielded=True`` every action goes through :func:`asv_safety.shield` (the ``filter``
mode's robust certificate) before it reaches the plant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from ..control import make_shield
from ..estimation import make_estimator, make_sensors
from ..model import CyberShipII
from ..planning import plan_route
from ..scenario import Scenario, load_scenario
from ..simulation import Plant, goal_error

__all__ = ["ChannelEnv"]

GOAL_BONUS = 10.0
VIOLATION_PENALTY = 10.0
EFFORT_WEIGHT = 1e-3


class ChannelEnv(gymnasium.Env):
    """The channel of a scenario (see the module docstring).

    Parameters
    ----------
    scenario : Scenario, str or Path
        The scenario, or its TOML file.
    shielded : bool
        Pass every action through the robust safety shield.
    t_max : float, optional
        Episode length (s); the scenario's ``simulation.t_max`` by default.
    terminate_on_violation : bool
        End the episode when a barrier is violated.
    render_mode : {"rgb_array"}, optional
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, scenario: Scenario | str | Path, *, shielded: bool = False, t_max: float | None = None,
                 terminate_on_violation: bool = True, render_mode: str | None = None) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        sc = self.scenario
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.shielded = bool(shielded)
        self.terminate_on_violation = bool(terminate_on_violation)
        self.dt = sc.controller.dt
        self.t_max = sc.simulation.t_max if t_max is None else float(t_max)
        lo, hi = np.array(sc.controller.u_min), np.array(sc.controller.u_max)
        self.action_space = spaces.Box(lo, hi, shape=(3,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float64)
        self.barriers = sc.barrier_set()
        self.route = plan_route(sc)
        self.plant = Plant(CyberShipII(sc.vessel), sc.flow_field(), self.dt, sc.simulation.substeps)
        self.shield = make_shield(sc) if self.shielded else None
        self.last_shield_info = None
        """The shield's full :class:`~asv_safety.control.StepInfo` of the latest step (timings included)."""
        self._x = sc.x0.copy()
        self._t = 0.0

    def __repr__(self) -> str:
        return f"ChannelEnv({self.scenario.name!r}, shielded={self.shielded}, t_max={self.t_max})"

    def _observe(self, F_prev: np.ndarray | None) -> np.ndarray:
        z = self._sensors.measure(self._t, self._x, self.plant.flow(self._x[:2]))
        self._x_hat, self._w_hat = self._estimator.step(self._t, F_prev, z)
        return np.concatenate([self._x_hat, self._w_hat])

    def _info(self, applied: np.ndarray | None) -> dict[str, Any]:
        c = self.barriers.clearances(self._x[:2], self._x[2])
        least = float(np.min(c, initial=np.inf))
        cov = getattr(self._estimator, "covariance", None)
        return {"clearance": least, "clearances": c, "constraint_violation": max(0.0, -least),
                "applied_action": applied, "position_cov": None if cov is None else cov[:2, :2], "t": self._t}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Back to the scenario's start; ``seed`` seeds the sensors, the gusts and the estimator's prior."""
        super().reset(seed=seed)
        rng_sensors, self._rng_gusts, rng_prior = np.random.default_rng(
            int(self.np_random.integers(0, 2**63 - 1))).spawn(3)
        self._sensors = make_sensors(self.scenario, rng_sensors)
        self._estimator = make_estimator(self.scenario, rng_prior)
        self._x, self._t = self.scenario.x0.copy(), 0.0
        self._estimator.reset(0.0, self._x)
        self._s = self.route.project(self._x[:2])
        if self.shield is not None:
            self.shield.reset()
        return self._observe(None), self._info(None)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (shielded if asked) over one control period."""
        desired = np.clip(np.asarray(action, dtype=float).reshape(3), self.action_space.low, self.action_space.high)
        F, shield_info = desired, None
        if self.shield is not None:
            cov = getattr(self._estimator, "covariance", None)
            F, shield_info = self.shield.filter(self._x_hat, self._w_hat, desired,
                                                position_cov=None if cov is None else cov[:2, :2])
        sigma = self.scenario.flow.gust_sigma
        gust = self._rng_gusts.normal(0.0, sigma, 2) if sigma > 0.0 else np.zeros(2)
        self._x = self.plant.step(self._x, F, gust)
        self._t += self.dt
        obs = self._observe(F)
        info = self._info(F)
        if shield_info is not None:
            self.last_shield_info = shield_info
            info["shield"] = {"status": shield_info.status.value, "slack_max": shield_info.slack_max,
                              "modified": float(np.max(np.abs(F - desired))),
                              "fallback": "" if shield_info.fallback is None else shield_info.fallback.rung}
        s = self.route.project(self._x[:2])
        reached = goal_error(self._x, self.scenario.x_goal) < self.scenario.goal.tolerance
        reward = (s - self._s) - EFFORT_WEIGHT * float(F @ F) * self.dt \
            - VIOLATION_PENALTY * info["constraint_violation"] + (GOAL_BONUS if reached else 0.0)
        self._s = s
        terminated = reached or (self.terminate_on_violation and info["constraint_violation"] > 0.0)
        truncated = not terminated and self._t >= self.t_max - 1e-9
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the channel with the hull at its true pose, shape (H, W, 3)."""
        if self.render_mode != "rgb_array":
            return None
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from ..plotting import channel_extent, draw_channel, draw_hull

        fig = Figure(figsize=(8, 3), dpi=60, layout="constrained")
        canvas = FigureCanvasAgg(fig)
        ax = fig.subplots()
        draw_channel(ax, self.scenario, channel_extent(self.scenario), arrows=False)
        v = self.scenario.vessel
        draw_hull(ax, self._x, v.length, v.beam, "tab:blue" if self.shielded else "tab:gray")
        ax.set_title(f"t = {self._t:.1f} s", fontsize=8)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()
