"""Monte Carlo campaigns: episodes, parallel runs, interruption and resume, Dask."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from asv_safety import ConfigError, plan_route
from asv_safety.campaign import TIMING_KEYS, aggregate, generate_episode, read_episodes, run_campaign
from asv_safety.cli import main

from .conftest import CONFIGS


def _no_timing(agg):
    return {k: v for k, v in agg.items() if k not in TIMING_KEYS}


def _no_timing_records(recs):
    # deadline misses are counted on the wall clock (the run itself does not depend on them): timing too
    drop = {"solve_ms", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "build_s", "deadline_misses"}
    return sorted(({k: v for k, v in r.items() if k not in drop} for r in recs), key=lambda r: r["episode"])


def test_episodes_are_deterministic_and_feasible(paper):
    for i in range(8):
        a, b = generate_episode(paper, i, 3, flow_offset=0.3), generate_episode(paper, i, 3, flow_offset=0.3)
        assert a == b
        assert len(a.obstacles) == len(paper.obstacles)
        assert a.obstacles != paper.obstacles
        assert plan_route(a).length > 0  # a collision-free route exists
        assert np.all(a.barrier_set().values(np.array(a.start.pose[:2])) >= 0)
        # the field plus its offset stays inside the robust box
        assert a.flow.scale + np.max(np.abs(a.flow.value)) <= a.flow.bound + 1e-12
    assert generate_episode(paper, 0, 3) != generate_episode(paper, 0, 4)


def test_small_campaign_runs_in_parallel(paper, tmp_path):
    agg = run_campaign(paper, "filter", 3, tmp_path, jobs=2, t_max=6.0, progress=False)
    recs = read_episodes(tmp_path / "episodes.jsonl")
    assert sorted(r["episode"] for r in recs) == [0, 1, 2]
    assert agg["episodes"] == 3 and agg["violation_rate"] == 0.0
    for key in ("success_rate", "time_to_goal_median", "solve_ms_p50", "solve_ms_p95", "solve_ms_p99",
                "slack_rate", "fallback_rate"):
        assert key in agg
    rec = recs[0]
    assert rec["episode_seed"] > 0 and "scenario_data" in rec and rec["scenario_data"]["obstacle"]
    assert json.loads((tmp_path / "aggregate.json").read_text())["episodes"] == 3
    with pytest.raises(ConfigError, match="--resume"):
        run_campaign(paper, "filter", 3, tmp_path, progress=False)


@pytest.mark.slow
def test_interrupted_campaign_resumes_to_the_same_aggregate(tmp_path):
    args = ["--mode", "filter", "--episodes", "8", "--jobs", "1", "--t-max", "10", "--no-progress"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["campaign", str(CONFIGS / "paper.toml"), *args, "--out", str(full)]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "asv_safety", "campaign", str(CONFIGS / "paper.toml"), *args,
                             "--out", str(cut)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            # Ctrl-C as a terminal gives it: a background job (make &, nohup) would ignore it
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and len(read_episodes(cut / "episodes.jsonl")) < 2:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    kept = read_episodes(cut / "episodes.jsonl")
    assert 2 <= len(kept) < 8, "the interrupt came too late to test anything"
    assert proc.returncode != 0
    assert main(["campaign", str(CONFIGS / "paper.toml"), *args, "--out", str(cut), "--resume"]) == 0
    a = json.loads((full / "aggregate.json").read_text())
    b = json.loads((cut / "aggregate.json").read_text())
    assert _no_timing(a) == _no_timing(b)
    assert _no_timing_records(read_episodes(full / "episodes.jsonl")) == \
        _no_timing_records(read_episodes(cut / "episodes.jsonl"))


def test_truncated_last_line_is_ignored_on_resume(paper, tmp_path):
    run_campaign(paper, "mpc", 2, tmp_path, t_max=2.0, progress=False)
    path = tmp_path / "episodes.jsonl"
    path.write_text(path.read_text() + '{"episode": 7, "safe": tr')  # killed mid-write
    agg = run_campaign(paper, "mpc", 3, tmp_path, t_max=2.0, resume=True, progress=False)
    assert agg["episodes"] == 3
    assert sorted(r["episode"] for r in read_episodes(path)) == [0, 1, 2]


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_episodes(paper, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        run_campaign(paper, "mpc", 2, tmp_path / "dask", t_max=3.0, backend="dask", scheduler=cl.scheduler_address,
                     progress=False)
    run_campaign(paper, "mpc", 2, tmp_path / "loky", t_max=3.0, jobs=2, progress=False)
    a = read_episodes(tmp_path / "dask" / "episodes.jsonl")
    b = read_episodes(tmp_path / "loky" / "episodes.jsonl")
    assert _no_timing_records(a) == _no_timing_records(b)


def test_aggregate_is_order_independent():
    recs = [{"episode": i, "mode": "filter", "safe": i != 1, "reached_goal": i != 2, "time_to_goal": 10.0 + i,
             "min_h_obstacle": 0.1 * i, "min_h_border": 0.2, "slack_steps": i % 2, "fallbacks": 0, "steps": 5,
             "solve_ms": [1.0, 2.0, 3.0]} for i in range(4)]
    a, b = aggregate(recs), aggregate(recs[::-1])
    assert a == b
    assert a["violation_rate"] == 0.25 and a["violations"] == [1] and a["success_rate"] == 0.75


# Campaign episodes where an earlier filter (the DCBF chain with a look-ahead) crossed a barrier: 22
# with the EKF (braked into a pocket between an obstacle and the bank), 89 with perfect information
# (it aimed at h = 0 and grazed the bank by 1.8 cm). The EKF is the one of the time (a single random
# walk for the flow): the crossing depended on its errors.
@pytest.mark.slow
@pytest.mark.parametrize("index, estimator", [(22, True), (89, False)], ids=["pocket-ekf", "bank-perfect"])
def test_former_campaign_violations_stay_safe(paper, index, estimator):
    import dataclasses

    from asv_safety import simulate

    from .conftest import no_budget

    sc = generate_episode(paper, index, seed=0)
    sc = no_budget(sc.replace(estimator=dataclasses.replace(sc.estimator, enabled=estimator,
                                                            flow_model="random-walk")))
    res = simulate(sc, mode="filter", t_max=50.0)
    assert res.safe, float(res.h.min())
    # the true hull keeps the least clearance from every barrier, up to the linearization tolerance
    assert float(res.clearance.min()) >= sc.filter.min_margin - 0.01, float(res.clearance.min())


def test_progress_bar_counts_and_never_prints_none(capsys):
    from asv_safety.campaign import _progress

    update = _progress(0, 3, True)
    update({"safe": True, "fallbacks": 0, "episode": 0})
    update({"safe": False, "fallbacks": 2, "episode": 1})
    update({"safe": True, "fallbacks": 1, "episode": 2})
    err = capsys.readouterr().err
    assert "None" not in err
    assert "unsafe=1, fallbacks=3" in err and "3/3" in err


def test_worker_warnings_come_back_as_one_line_messages(recwarn, capsys):
    import logging
    import warnings

    from asv_safety import FallbackWarning
    from asv_safety._parallel import call_in_worker

    def noisy(x):
        logging.getLogger("asv_safety.control.base").warning("mpc: fell back to brake (infeasible: x)")
        warnings.warn("mpc: fell back to brake (infeasible: x)", FallbackWarning, stacklevel=1)
        warnings.warn("a solver said\nsomething", UserWarning, stacklevel=1)
        return 2 * x

    # as in a worker process (another pid): nothing printed, everything handed back once
    value, messages = call_in_worker(-1, noisy, 21)
    assert value == 42
    assert messages == ["mpc: fell back to brake (infeasible: x)", "UserWarning: a solver said\nsomething"]
    assert not capsys.readouterr().err and not [w for w in recwarn if w.category is FallbackWarning]
    # in the parent's own process the call is plain: warnings flow as usual
    with pytest.warns(UserWarning, match="a solver said"):
        value, messages = call_in_worker(os.getpid(), noisy, 1)
    assert value == 2 and messages == []


def test_campaign_set_overrides_the_base(tmp_path, capsys):
    out = tmp_path / "camp"
    assert main(["campaign", str(CONFIGS / "paper.toml"), "--mode", "mpc", "--episodes", "1", "--t-max", "0.4",
                 "--set", "controller.horizon=5", "--out", str(out), "--no-progress"]) == 0
    rec = read_episodes(out / "episodes.jsonl")[0]
    assert rec["scenario_data"]["controller"]["horizon"] == 5


def test_aggregate_carries_the_least_clearances():
    recs = [{"episode": i, "mode": "filter", "safe": True, "reached_goal": True, "time_to_goal": 60.0,
             "min_h_obstacle": 0.3, "min_h_border": 0.2, "min_clearance_obstacle": 0.1 + 0.1 * i,
             "min_clearance_border": 0.4 - 0.1 * i, "slack_steps": 0, "fallbacks": 0, "steps": 5, "solve_ms": [1.0]}
            for i in range(3)]
    agg = aggregate(recs)
    assert agg["min_clearance_obstacle"] == pytest.approx(0.1) and agg["min_clearance_border"] == pytest.approx(0.2)
    old = [{k: v for k, v in r.items() if not k.startswith("min_clearance")} for r in recs]
    assert aggregate(old)["min_clearance_obstacle"] is None  # records of an older version still aggregate
