"""Monte Carlo campaigns: randomized episodes in parallel, resumable, aggregated.

An episode is the base scenario with:

- a new obstacle layout, feasible by construction: the same number of obstacles,
  one per slot along the channel, each leaving a passage of at least two hull
  widths on one side, and checked by the route planner;
- start and goal perturbed across the channel (and the start heading);
- its own noise seed;
- optionally, a uniform flow offset within the robust set's bound (the field plus
  offset never leaves the box).

Episodes are independent and deterministic given ``(seed, index)``. They run
through joblib (processes, or a Dask cluster) and are appended, as they finish,
to ``episodes.jsonl``: one JSON line per episode, written by one ``write`` on a
file opened for appending, then fsync'ed. The file is never rewritten: an
interrupted campaign keeps every finished episode, a line cut by a kill is
ended with a newline before the next append and ignored when read, and
``resume`` runs only the missing episodes.

When a campaign starts, ``manifest.json`` records what its episodes depend on
(the resolved scenario's SHA-256, the mode, the randomization family, the seed,
the estimator, the flow offset, ``t_max`` and the package version). ``resume``
refuses any difference with a :class:`~asv_safety.errors.ConfigError` and leaves
the directory untouched.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from . import _checks as check
from . import limits
from ._files import atomic_write_text, check_output_dir
from ._parallel import call_in_worker, replay
from .barriers import CircleObstacle
from .campaign_store import (
    EPISODES,
    FAMILY,
    MANIFEST,
    append_line,
    campaign_manifest,
    check_manifest,
    open_for_append,
    prepare,
    read_episodes,
    scenario_hash,
)
from .errors import ConfigError
from .planning import plan_route
from .scenario import Scenario, scenario_to_dict

__all__ = ["EPISODES", "FAMILY", "MANIFEST", "generate_episode", "run_episode", "run_campaign", "aggregate",
           "aggregate_markdown", "campaign_manifest", "check_manifest", "read_episodes", "scenario_hash",
           "scenario_to_dict"]


def _channel_y_range(sc: Scenario, x: float) -> tuple[float, float]:
    """Lowest and highest y inside every border at abscissa ``x`` (hull margin included)."""
    lo, hi = -math.inf, math.inf
    for b in sc.borders:
        if abs(b.b) < 1e-12:
            continue
        # b y >= -a x - c + r_a |n|
        bound = (-b.a * x - b.c + sc.vessel.hull_radius * math.hypot(b.a, b.b)) / b.b
        if b.b > 0:
            lo = max(lo, bound)
        else:
            hi = min(hi, bound)
    return lo, hi


def generate_episode(base: Scenario, index: int, seed: int = 0, flow_offset: float = 0.0,
                     max_tries: int = 200) -> Scenario:
    """The ``index``-th randomized scenario of a campaign (deterministic).

    Raises
    ------
    ConfigError
        When no feasible layout is found in ``max_tries`` draws.
    """
    rng = np.random.default_rng([seed, index])
    r_a = base.vessel.hull_radius
    n_obs = len(base.obstacles)
    radii = [o.radius for o in base.obstacles] or [0.4]
    x0, x1 = base.start.pose[0], base.goal.pose[0]
    for _ in range(max_tries):
        sy = rng.uniform(-0.3, 0.3)
        gy = rng.uniform(-0.3, 0.3)
        start = dataclasses.replace(base.start, pose=(x0, base.start.pose[1] + sy,
                                                      base.start.pose[2] + rng.uniform(-0.1, 0.1)))
        goal = dataclasses.replace(base.goal, pose=(x1, base.goal.pose[1] + gy, base.goal.pose[2]))
        obstacles = []
        if n_obs:
            edges = np.linspace(min(x0, x1) + 3.0, max(x0, x1) - 3.0, n_obs + 1)
            for i in range(n_obs):
                r = float(rng.choice(radii))
                width = edges[i + 1] - edges[i]
                cx = rng.uniform(edges[i] + 0.25 * width, edges[i + 1] - 0.25 * width)
                lo, hi = _channel_y_range(base, cx)
                cy = rng.uniform(lo, hi)
                # a passage of two hull beams above or below the hull-inflated circle
                above, below = hi - (cy + r + r_a), (cy - r - r_a) - lo
                if max(above, below) < 2.0 * base.vessel.beam:
                    break
                obstacles.append(CircleObstacle((float(cx), float(cy)), r))
            if len(obstacles) != n_obs:
                continue
        flow = base.flow
        if flow_offset > 0.0:
            bound = min(base.flow.half_widths)
            room = max(0.0, bound - (abs(base.flow.scale) if base.flow.field == "paper" else 0.0))
            amp = min(flow_offset, room)
            off = rng.uniform(-amp, amp, 2)
            value = tuple(float(v) for v in (off if base.flow.field != "uniform" else
                                             np.clip(np.array(base.flow.value) + off, -bound, bound)))
            field = base.flow.field if base.flow.field != "none" else "uniform"
            flow = dataclasses.replace(base.flow, field=field, value=value)
        sim = dataclasses.replace(base.simulation, seed=int(rng.integers(0, 2**31 - 1)))
        try:
            suffix = f"-ep{index}"
            sc = base.replace(name=base.name[:200 - len(suffix)] + suffix, start=start, goal=goal,
                              obstacles=tuple(obstacles), flow=flow, simulation=sim)
            plan_route(sc)
        except ConfigError:
            continue
        return sc
    raise ConfigError(f"no feasible episode layout found for episode {index} in {max_tries} draws")


def run_episode(base: Scenario, mode: str, index: int, seed: int, flow_offset: float = 0.0,
                t_max: float | None = None) -> dict[str, Any]:
    """Generate and simulate one episode; its summary record (JSON-able)."""
    from .simulation import simulate

    sc = generate_episode(base, index, seed, flow_offset)
    res = simulate(sc, mode=mode, t_max=t_max)
    rec = res.summary()
    rec.update({"episode": index, "campaign_seed": seed, "episode_seed": sc.simulation.seed,
                "solve_ms": [round(float(v), 4) for v in res.solve_ms], "scenario_data": scenario_to_dict(sc)})
    return json.loads(json.dumps(rec, default=float))


def _check_arguments(base: Scenario, episodes: int, jobs: int, seed: int, flow_offset: float,
                     t_max: float | None) -> None:
    check.integer("episodes", episodes, 1, limits.MAX_EPISODES)
    check.integer("jobs", jobs, 1, limits.MAX_JOBS)
    check.integer("seed", seed, 0)
    check.nonnegative("flow_offset", flow_offset)
    if t_max is not None:
        limits.check_run_length(check.positive("t_max", t_max), base.controller.dt, base.simulation.substeps,
                                where="t_max")


def run_campaign(base: Scenario, mode: str, episodes: int, out_dir: str | Path, *, jobs: int = 1, seed: int = 0,
                 resume: bool = False, flow_offset: float = 0.0, t_max: float | None = None,
                 backend: str = "loky", scheduler: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) a campaign; writes ``manifest.json``, ``episodes.jsonl``, ``aggregate.json`` and
    ``aggregate.md``.

    Raises
    ------
    ConfigError
        On bad arguments; when ``out_dir`` already holds episodes and ``resume`` is false; when
        ``resume`` finds a campaign started with other settings (:func:`check_manifest`), which it
        leaves untouched.
    """
    from joblib import Parallel, delayed, parallel_config

    _check_arguments(base, episodes, jobs, seed, flow_offset, t_max)
    out = check_output_dir(out_dir, "out")
    done = prepare(out, campaign_manifest(base, mode, seed, flow_offset, t_max), resume)
    finished = {e["episode"] for e in done}
    todo = [i for i in range(episodes) if i not in finished]
    client, parent = None, os.getpid()
    if backend == "dask":
        from dask.distributed import Client

        try:
            client = Client(scheduler) if scheduler else Client(processes=False)
        except (OSError, ValueError, TypeError) as exc:  # an address that is not a reachable scheduler
            raise ConfigError(f"--scheduler {scheduler!r}: cannot connect ({exc})", field="scheduler") from None
    fd = open_for_append(out / EPISODES)
    try:
        with parallel_config(backend=backend, n_jobs=jobs):
            results: Iterable[tuple[dict[str, Any], list[str]]] = Parallel(return_as="generator_unordered")(
                delayed(call_in_worker)(parent, run_episode, base, mode, i, seed, flow_offset, t_max) for i in todo)
            bar = _progress(len(finished), episodes, progress, sum(not e["safe"] for e in done))
            for rec, messages in results:
                replay(messages, prefix=f"episode {rec['episode']}: ")
                append_line(fd, json.dumps(rec))
                done.append(rec)
                bar(rec)
    finally:
        os.close(fd)
        if client is not None:
            client.close()
    agg = aggregate(done, episodes)
    atomic_write_text(out / "aggregate.json", json.dumps(agg, indent=2) + "\n")
    atomic_write_text(out / "aggregate.md", aggregate_markdown(agg))
    return agg


def _progress(n_done: int, total: int, enabled: bool, unsafe: int = 0):
    """A tqdm bar over the episodes, its postfix the running counts of unsafe episodes and fallbacks."""
    if not enabled:
        return lambda rec: None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency; stay quiet without it
        return lambda rec: None
    bar = tqdm(total=total, initial=n_done, unit="episode", leave=True, dynamic_ncols=True)
    counts = {"unsafe": unsafe, "fallbacks": 0}

    def update(rec: dict[str, Any]) -> None:
        counts["unsafe"] += 0 if rec["safe"] else 1
        counts["fallbacks"] += int(rec["fallbacks"])
        bar.set_postfix(counts, refresh=False)
        bar.update(1)
        if bar.n >= total:
            bar.close()

    return update


def aggregate(records: list[dict[str, Any]], planned: int | None = None) -> dict[str, Any]:
    """Rates and percentiles over episode records (independent of their order)."""
    recs = sorted(records, key=lambda r: r["episode"])
    n = len(recs)
    if n == 0:
        return {"episodes": 0}
    unsafe = [r["episode"] for r in recs if not r["safe"]]
    reached = [r for r in recs if r["reached_goal"]]
    ms = np.concatenate([np.asarray(r["solve_ms"], dtype=float) for r in recs]) if n else np.zeros(0)
    return {
        "mode": recs[0]["mode"],
        "episodes": n,
        "planned": planned if planned is not None else n,
        "violation_rate": len(unsafe) / n,
        "violations": unsafe,
        "success_rate": len(reached) / n,
        "time_to_goal_median": float(np.median([r["time_to_goal"] for r in reached])) if reached else None,
        "min_h_obstacle": min((r["min_h_obstacle"] for r in recs if r["min_h_obstacle"] is not None), default=None),
        "min_h_border": min((r["min_h_border"] for r in recs if r["min_h_border"] is not None), default=None),
        "min_clearance_obstacle": _least(recs, "min_clearance_obstacle"),
        "min_clearance_border": _least(recs, "min_clearance_border"),
        "slack_rate": float(np.mean([r["slack_steps"] > 0 for r in recs])),
        "fallback_rate": float(np.mean([r["fallbacks"] > 0 for r in recs])),
        "fallback_steps": int(sum(r["fallbacks"] for r in recs)),
        "steps": int(sum(r["steps"] for r in recs)),
        "solve_ms_p50": float(np.percentile(ms, 50)) if ms.size else None,
        "solve_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
        "solve_ms_p99": float(np.percentile(ms, 99)) if ms.size else None,
    }


def _least(records: list[dict[str, Any]], key: str) -> float | None:
    """The smallest value of ``key`` over the records that have it (older records may not)."""
    return min((r[key] for r in records if r.get(key) is not None), default=None)


TIMING_KEYS = ("solve_ms_p50", "solve_ms_p95", "solve_ms_p99")
"""Aggregate fields that depend on the machine's speed (not reproducible across runs)."""


def aggregate_markdown(agg: dict[str, Any]) -> str:
    """The aggregate as a one-row markdown table."""
    keys = ["mode", "episodes", "violation_rate", "success_rate", "time_to_goal_median", "min_clearance_obstacle",
            "min_clearance_border", "min_h_obstacle", "min_h_border", "slack_rate", "fallback_rate", "solve_ms_p50",
            "solve_ms_p95", "solve_ms_p99"]

    def f(v: Any) -> str:
        return "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

    return ("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n| "
            + " | ".join(f(agg.get(k)) for k in keys) + " |\n")
