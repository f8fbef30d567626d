"""The gymnasium environment: the checker passes, info carries the clearance, the shield prevents collisions."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from asv_safety.envs import ChannelEnv  # noqa: E402

from .conftest import CONFIGS  # noqa: E402


@pytest.mark.parametrize("shielded", [False, True])
def test_gymnasium_checker_passes(paper, shielded):
    env = ChannelEnv(paper, shielded=shielded, t_max=2.0, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on unbounded observation boxes
        check_env(env, skip_render_check=False)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8


def test_registered_and_info(paper):
    import asv_safety.envs  # noqa: F401

    env = gymnasium.make("asv_safety/Channel-v0", scenario=str(CONFIGS / "paper.toml"), t_max=1.0)
    obs, info = env.reset(seed=3)
    assert obs.shape == (8,) and env.observation_space.contains(obs)
    bs = paper.barrier_set()
    obs, reward, terminated, truncated, info = env.step(np.array([8.0, 0.0, 0.0]))
    true = env.unwrapped._x
    np.testing.assert_allclose(info["clearances"], bs.clearances(true[:2], true[2]))  # the hull at its heading
    assert info["clearance"] == pytest.approx(bs.clearances(true[:2], true[2]).min())
    assert info["constraint_violation"] == 0.0 and not terminated
    np.testing.assert_array_equal(info["applied_action"], [8.0, 0.0, 0.0])
    # the reward: progress along the route minus 1e-3 |F|^2 dt
    from asv_safety import plan_route

    route = plan_route(paper)
    progress = route.project(true[:2]) - route.project(paper.x0[:2])
    assert progress > 0.0 and reward == pytest.approx(progress - 1e-3 * 64.0 * 0.2)


def test_violation_is_reported_and_ends_the_episode(paper):
    env = ChannelEnv(paper, t_max=30.0)
    env.reset(seed=0)
    for _ in range(150):  # full sway thrust towards the bank y = 0
        _, _, terminated, truncated, info = env.step(np.array([0.0, -8.0, 0.0]))
        if terminated or truncated:
            break
    assert terminated and info["constraint_violation"] > 0.0
    assert info["constraint_violation"] == pytest.approx(-info["clearance"])


def test_shielded_random_policy_does_not_collide(paper):
    raw, shielded = ChannelEnv(paper, t_max=8.0), ChannelEnv(paper, shielded=True, t_max=8.0)
    worst = {}
    for name, env in (("raw", raw), ("shielded", shielded)):
        least = np.inf
        for seed in (2, 3):
            env.reset(seed=seed)
            env.action_space.seed(seed)
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(env.action_space.sample())
                least = min(least, info["clearance"])
                done = terminated or truncated
        worst[name] = least
    assert worst["shielded"] > 0.0
    assert info["shield"]["status"] in ("optimal", "optimal_inaccurate") and "modified" in info["shield"]
