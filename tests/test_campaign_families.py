"""Campaign families: every episode valid, each family's defining property, determinism, the CLI.

The properties are measured here from the geometry itself (the channel of configs/paper.toml
has straight banks at y = 0 and y = 5), not with the generators' own helpers. The ``paper``
family is checked against values drawn by the campaign code from before families existed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from asv_safety import ConfigError, load_scenario
from asv_safety.campaign import generate_episode
from asv_safety.families import FAMILIES, family_lines, generate
from asv_safety.hull import vessel_hull
from asv_safety.planning import lateral_radius, plan_route, route_with_clearance

from .conftest import CONFIGS

N = 30
STRAIGHT = ("paper", "crossflow", "narrows", "clutter", "start-state")
LOWER_BANK, UPPER_BANK = 0.0, 5.0  # configs/paper.toml


@pytest.fixture(scope="module")
def bend():
    return load_scenario(CONFIGS / "bend.toml")


@pytest.fixture(scope="module")
def episodes(paper, bend):
    """N episodes of every family (campaign seed 5), on paper.toml, or bend.toml for bend."""
    out = {name: [generate(paper, i, 5, family=name) for i in range(N)] for name in STRAIGHT}
    out["bend"] = [generate(bend, i, 5, family="bend") for i in range(N)]
    return out


def _hull_clearance(sc, points, r_a):
    """Least distance of a circle of radius ``r_a`` at any of ``points`` ((2,) or (n, 2)) to an obstacle or bank."""
    import shapely

    p = np.atleast_2d(np.asarray(points, dtype=float))
    least = math.inf
    for o in sc.obstacles:
        least = min(least, float(np.min(np.linalg.norm(p - o.center, axis=1))) - o.radius - r_a)
    for b in sc.borders:
        least = min(least, float(np.min((b.a * p[:, 0] + b.b * p[:, 1] + b.c) / math.hypot(b.a, b.b))) - r_a)
    if sc.waterway is not None:
        water = Polygon(sc.waterway.exterior, sc.waterway.interiors)
        sign = np.where(shapely.contains_xy(water, p[:, 0], p[:, 1]), 1.0, -1.0)
        least = min(least, float(np.min(sign * shapely.distance(water.boundary, shapely.points(p)))) - r_a)
    return least


@pytest.mark.parametrize("family", [*STRAIGHT, "bend"])
def test_every_episode_is_valid_and_has_a_route_for_the_hull(family, episodes):
    for i, sc in enumerate(episodes[family]):
        # start and goal: the hull clear of every obstacle, bank and hole
        hull = vessel_hull(sc.vessel)  # its circles at the start's and the goal's headings
        for pose in (sc.start.pose, sc.goal.pose):
            assert _hull_clearance(sc, hull.centres(pose[:2], pose[2]), hull.radius) >= 0.0
        # the route every run plans exists and keeps clear all along how far the hull reaches across it
        # (bend: with the full clearance)
        c = sc.route.clearance if family == "bend" else 0.0
        route = route_with_clearance(sc, c) if family == "bend" else plan_route(sc)
        assert route is not None
        pts = route.point(np.arange(0.0, route.length, 0.1))
        assert _hull_clearance(sc, pts, lateral_radius(sc)) >= c - 1e-6
        assert np.allclose(pts[0], sc.start.pose[:2]) and np.allclose(route.point(route.length), sc.goal.pose[:2])
        assert sc.name.endswith(f"-ep{i}")
    seeds = {sc.simulation.seed for sc in episodes[family]}
    assert len(seeds) == N  # a noise seed of its own


@pytest.mark.parametrize("family", [*STRAIGHT, "bend"])
def test_episodes_are_deterministic_in_seed_and_index(family, episodes, paper, bend):
    base = bend if family == "bend" else paper
    for i in (0, 7):
        assert generate(base, i, 5, family=family) == episodes[family][i]
    assert generate(base, 0, 6, family=family) != episodes[family][0]
    assert len({repr(sc.obstacles) + repr(sc.start) for sc in episodes[family]}) == N


# Drawn by the campaign code of before families (one randomization, no --family): scenario,
# episode, seed -> obstacle centres, start pose, goal pose, noise seed. Episode 22 of paper is the
# one a pinned regression uses; slalom 14 and narrows 3 have routes only with half the clearance
# (so a family that asked for the full clearance would draw others), harbour is a polygon waterway.
BEFORE = {
    ("paper", 22, 0): ([4.5699, 1.0274, 10.469, 1.9396, 14.7096, 3.6156, 18.9724, 1.498], None, None, 229519810),
    ("slalom", 14, 0): ([6.2824, 2.1875, 11.8096, 1.3007, 17.0338, 3.202], [0.0, 2.0327, 0.0695],
                        [22.0, 1.7962, 0.0], 551330882),
    ("narrows", 3, 0): ([5.797, 3.4868, 12.871, 3.1175], [0.0, 1.737, -0.0357], [20.0, 3.2162, 0.0], 444960990),
    ("harbour", 0, 0): ([], [2.0, 0.0822, -0.0918], [42.0, -8.1381, -1.5708], 161576974),
}


@pytest.mark.parametrize("name, index, seed", list(BEFORE))
def test_paper_draws_the_episodes_campaigns_drew_before_families(name, index, seed):
    base = load_scenario(CONFIGS / f"{name}.toml")
    centres, start, goal, noise = BEFORE[name, index, seed]
    sc = generate_episode(base, index, seed=seed)
    assert sc == generate(base, index, seed, family="slots") == generate(base, index, seed, family="paper")
    assert [c for o in sc.obstacles for c in o.center] == pytest.approx(centres, abs=1e-4)
    if start is not None:
        assert list(sc.start.pose) == pytest.approx(start, abs=1e-4)
        assert list(sc.goal.pose) == pytest.approx(goal, abs=1e-4)
    assert sc.simulation.seed == noise and sc.flow == base.flow


def test_paper_slots_keep_the_base_radii_and_perturb_the_ends_by_at_most_0_3_m(paper, episodes):
    for ep in episodes["paper"]:
        assert [o.radius for o in ep.obstacles] == [0.4] * 4 and ep.flow == paper.flow
        assert abs(ep.start.pose[1] - paper.start.pose[1]) <= 0.3 and abs(ep.goal.pose[1] - paper.goal.pose[1]) <= 0.3
        assert abs(ep.start.pose[2] - paper.start.pose[2]) <= 0.1
        xs = [o.center[0] for o in ep.obstacles]
        assert xs == sorted(xs) and 3.0 <= xs[0] and xs[-1] <= 22.0  # one per slot, 3 m kept free at the ends


def test_crossflow_is_a_uniform_flow_inside_the_box_and_moves_some_goals_to_the_bank(paper, episodes):
    r_a, (bx, by) = paper.vessel.hull_radius, paper.flow.half_widths
    at_bank, angles = 0, []
    for sc in episodes["crossflow"]:
        w = np.array(sc.flow.value)
        assert sc.flow.field == "uniform" and sc.flow.bound == paper.flow.bound
        assert abs(w[0]) <= bx + 1e-12 and abs(w[1]) <= by + 1e-12
        # the strength is 0.3 to 1 times the largest force along its direction inside the box
        largest = min(bx / max(abs(w[0]) / np.linalg.norm(w), 1e-12), by / max(abs(w[1]) / np.linalg.norm(w), 1e-12))
        assert 0.3 - 1e-9 <= np.linalg.norm(w) / largest <= 1.0 + 1e-9
        angles.append(math.atan2(w[1], w[0]))
        gy = sc.goal.pose[1]
        pushed = gy - LOWER_BANK - r_a if w[1] < 0 else UPPER_BANK - gy - r_a  # hull clearance to that bank
        if abs(pushed - 0.6) < 1e-9:
            at_bank += 1
        else:
            assert abs(gy - paper.goal.pose[1]) <= 0.3
        assert len(sc.obstacles) == len(paper.obstacles)
    assert 3 <= at_bank <= 18  # about 30 % of 30
    assert len({int((a + math.pi) // (math.pi / 2)) for a in angles}) == 4  # every quadrant


def _openings(sc):
    """Widths of the free water between the banks and the obstacles across the line of the obstacles."""
    x = sc.obstacles[0].center[0]
    assert all(abs(o.center[0] - x) < 1e-9 for o in sc.obstacles)
    solid = sorted([(-math.inf, LOWER_BANK), (UPPER_BANK, math.inf)]
                   + [(o.center[1] - o.radius, o.center[1] + o.radius) for o in sc.obstacles])
    gaps, top = [], solid[0][1]
    for lo, hi in solid[1:]:
        if lo > top:
            gaps.append(lo - top)
        top = max(top, hi)
    return gaps


def test_narrows_smallest_gap_is_between_1_5_and_3_m_and_in_the_way(paper, episodes):
    r_a, kinds, smallest = paper.vessel.hull_radius, set(), []
    for sc in episodes["narrows"]:
        kinds.add(len(sc.obstacles))
        gaps = _openings(sc)
        assert gaps and 1.5 - 1e-9 <= min(gaps) <= 3.0 + 1e-9, gaps
        smallest.append(min(gaps))
        if len(sc.obstacles) == 2:
            assert len(gaps) == 1  # a gate: both obstacles reach into their bank
        # the straight segment from start to goal crosses an obstacle inflated by the hull
        a, b = np.array(sc.start.pose[:2]), np.array(sc.goal.pose[:2])
        t = np.linspace(0.0, 1.0, 2001)[:, None]
        line = a + t * (b - a)
        assert any(np.min(np.linalg.norm(line - o.center, axis=1)) < o.radius + r_a for o in sc.obstacles)
    assert kinds == {1, 2}
    assert min(smallest) < 1.6 and max(smallest) > 2.5  # the range is used, not one value
    assert sum(g < 2.5 for g in smallest) >= N // 3


def test_narrows_gates_narrower_than_the_full_clearance_are_on_the_route(paper, episodes):
    full = 2.0 * (paper.vessel.hull_radius + paper.route.clearance)  # the gap a full-clearance route needs
    through = 0
    for sc in episodes["narrows"]:
        if len(sc.obstacles) != 2 or min(_openings(sc)) >= full:
            continue
        lo, hi = sorted(sc.obstacles, key=lambda o: o.center[1])
        route = plan_route(sc)
        pts = route.point(np.linspace(0.0, route.length, 4001))
        k = int(np.argmin(np.abs(pts[:, 0] - lo.center[0])))  # where the route crosses the gate's line
        assert lo.center[1] + lo.radius < pts[k, 1] < hi.center[1] - hi.radius
        through += 1
    assert through >= 3


def test_clutter_clusters_and_their_passages(paper, episodes):
    counts = set()
    for sc in episodes["clutter"]:
        obs = sorted(sc.obstacles, key=lambda o: o.center[0])
        clusters, current = [], [obs[0]]
        for o in obs[1:]:
            if o.center[0] - current[-1].center[0] > 1.8:
                clusters.append(current)
                current = []
            current.append(o)
        clusters.append(current)
        counts.add(len(clusters))
        assert len(clusters) in (1, 2)
        for cl in clusters:
            assert 3 <= len(cl) <= 6
            assert all(0.2 <= o.radius <= 0.5 for o in cl)
            below = min(o.center[1] - o.radius for o in cl) - LOWER_BANK
            above = UPPER_BANK - max(o.center[1] + o.radius for o in cl)
            assert max(below, above) >= 1.5 - 1e-9  # a passage beside the cluster
        for i, o in enumerate(obs):
            assert all(math.dist(o.center, q.center) >= o.radius + q.radius - 1e-9 for q in obs[i + 1:])
    assert counts == {1, 2}


def test_start_state_heading_surge_sway_and_yaw_rate(paper, episodes):
    headings, surges = [], []
    for sc in episodes["start-state"]:
        u, v, r = sc.start.velocity
        psi = math.remainder(sc.start.pose[2], 2 * math.pi)  # the channel runs along +x
        assert abs(psi) <= math.pi / 4 + 1e-12 and 0.0 <= u <= 0.5 and abs(v) <= 0.05 and abs(r) <= 0.1
        headings.append(psi)
        surges.append(u)
        # one second at the start velocity keeps the hull clear
        ahead = np.array(sc.start.pose[:2]) + np.array([u * math.cos(psi) - v * math.sin(psi),
                                                        u * math.sin(psi) + v * math.cos(psi)])
        assert _hull_clearance(sc, ahead, sc.vessel.hull_radius) >= 0.0  # the enclosing circle, as the family
        assert len(sc.obstacles) == len(paper.obstacles)
    assert max(headings) > 0.5 and min(headings) < -0.5 and max(surges) > 0.35 and min(surges) < 0.15


@pytest.mark.parametrize("family, base, needle", [
    ("paper", "bend-obstacles", "--family paper does not fit this scenario: 'bend-ep0' has obstacles but lacks a "
                                "\\[\\[border\\]\\] bank below and one above"),
    ("narrows", "bend", "--family narrows does not fit"),
    ("bend", "paper", "--family bend does not fit this scenario: 'paper' has no \\[waterway\\]"),
    ("crossflow", "no-bound", "--family crossflow does not fit this scenario: 'paper' has no flow bound"),
    ("crossflow", "channel-frame", "bounds its flow in the channel frame"),
    ("clutter", "short", "start and goal less than 10 m apart"),
    ("nope", "paper", "--family must be one of 'paper', .*got 'nope'"),
])
def test_a_family_that_does_not_fit_is_refused_naming_family(family, base, needle, paper, bend):
    import dataclasses

    sc = {"bend": bend, "paper": paper, "bend-obstacles": generate(bend, 0, family="bend"),
          "no-bound": paper.replace(flow=dataclasses.replace(paper.flow, bound=0.0)),
          "channel-frame": paper.replace(flow=dataclasses.replace(paper.flow, bound_frame="channel",
                                                                  centerline=[[0.0, 2.5], [25.0, 2.5]])),
          "short": paper.replace(goal=dataclasses.replace(paper.goal, pose=(8.0, 3.0, 0.0)), obstacles=())}[base]
    with pytest.raises(ConfigError, match=needle) as info:
        generate(sc, 0, family=family)
    assert info.value.field == "--family"


def test_paper_takes_a_polygon_waterway_without_obstacles_as_before(bend):
    # only start and goal move (the campaign drew such episodes before families existed)
    sc = generate(bend, 3, 1, family="paper")
    assert sc.obstacles == () and sc.waterway == bend.waterway and sc.start != bend.start
    assert math.dist(sc.start.pose[:2], bend.start.pose[:2]) <= 0.3 + 1e-12


def test_an_unknown_family_names_every_known_one(paper):
    with pytest.raises(ConfigError, match="--family must be one of") as info:
        generate_episode(paper, 0, family="crosflow")
    assert all(repr(name) in str(info.value) for name in FAMILIES) and "'crossflow'" in str(info.value)


def test_flow_offset_only_where_the_family_keeps_the_flow(paper):
    with pytest.raises(ConfigError, match="--flow-offset applies to the families paper, narrows") as info:
        generate(paper, 0, family="crossflow", flow_offset=0.2)
    assert info.value.field == "--flow-offset"
    sc = generate(paper, 0, family="clutter", flow_offset=0.2)
    assert sc.flow.field == "paper" and 0 < max(map(abs, sc.flow.value)) <= 0.2


def test_no_feasible_draw_is_a_clear_error(paper):
    import dataclasses

    # a 2.6 m channel: no room for a gate the route planner passes with its clearance
    upper = dataclasses.replace(paper.borders[1], c=2.6)
    narrow = paper.replace(borders=(paper.borders[0], upper), obstacles=(),
                           start=dataclasses.replace(paper.start, pose=(0.0, 1.3, 0.0)),
                           goal=dataclasses.replace(paper.goal, pose=(25.0, 1.3, 0.0)))
    with pytest.raises(ConfigError, match="no feasible narrows layout found for episode 3 in 20 draws") as info:
        generate(narrow, 3, family="narrows", max_tries=20)
    assert info.value.field == "--family"


def test_family_lines_one_per_family():
    lines = family_lines()
    assert [line.split()[0] for line in lines] == list(FAMILIES) == [*STRAIGHT[:4], "start-state", "bend", "traffic"]


CLI = ["--mode", "mpc", "--t-max", "0.4", "--seed", "2", "--jobs", "1", "--no-progress"]


def test_cli_campaign_of_a_family_records_it_refuses_another_on_resume_and_repeats_an_episode(tmp_path, capsys):
    import json

    from asv_safety.campaign import EPISODES, MANIFEST, read_episodes
    from asv_safety.cli import main

    out = tmp_path / "narrows"
    assert main(["campaign", str(CONFIGS / "paper.toml"), "--family", "narrows", "--episodes", "1", *CLI,
                 "--out", str(out)]) == 0
    assert "| narrows |" in capsys.readouterr().out  # the aggregate table names the family
    assert json.loads((out / MANIFEST).read_text())["family"] == "narrows"
    assert json.loads((out / "aggregate.json").read_text())["family"] == "narrows"
    (rec,) = read_episodes(out / EPISODES)
    assert rec["family"] == "narrows" and rec["episode"] == 0 and rec["campaign_seed"] == 2
    ran = generate(load_scenario(CONFIGS / "paper.toml"), 0, 2, family="narrows")
    assert [o["center"] for o in rec["scenario_data"]["obstacle"]] == [list(o.center) for o in ran.obstacles]

    # resume with another family (or none, i.e. paper): refused, one line, exit 2, nothing written
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for other in (["--family", "clutter"], []):
        assert main(["campaign", str(CONFIGS / "paper.toml"), *other, "--episodes", "2", *CLI, "--out", str(out),
                     "--resume"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        assert f"family = 'narrows', not '{other[1] if other else 'paper'}' (--family differs)" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    # the episode alone, from the scenario its record holds: the same run
    again = tmp_path / "again"
    assert main(["run", "--from", str(out), "--episode", "0", "--no-plot", "--out", str(again)]) == 0
    summary = json.loads((again / "summary.json").read_text())
    assert summary["scenario_data"] == rec["scenario_data"]
    assert {k: summary[k] for k in ("mode", "seed", "steps", "t_max", "min_h_obstacle", "min_h_border")} == {
        k: rec[k] for k in ("mode", "seed", "steps", "t_max", "min_h_obstacle", "min_h_border")}
    capsys.readouterr()
    assert main(["run", "--from", str(out), "--episode", "5", "--no-plot", "--out", str(tmp_path / "x")]) == 2
    assert "holds no finished episode 5" in capsys.readouterr().err


def test_cli_unknown_family_is_one_line_listing_the_families_and_list_families(tmp_path, capsys):
    from asv_safety.cli import main

    assert main(["campaign", str(CONFIGS / "paper.toml"), "--family", "nope", *CLI, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown family 'nope'" in err
    assert all(name in err for name in FAMILIES)
    assert not (tmp_path / "o").exists()
    assert main(["campaign", "--list-families"]) == 0
    assert capsys.readouterr().out.splitlines() == family_lines()
    assert main(["campaign", str(CONFIGS / "bend.toml"), "--family", "clutter", *CLI, "--out",
                 str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--family clutter does not fit this scenario" in err
    assert not (tmp_path / "b").exists()
