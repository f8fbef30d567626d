"""Monte Carlo campaigns: randomized episodes in parallel, resumable, aggregated.

An episode is the base scenario redrawn by a *family* (:mod:`asv_safety.families`, the
Campaigns section of ``docs/reliability.md``): ``paper`` (the default: the base's obstacles
moved to new slots along the channel, start and goal perturbed), ``crossflow``, ``narrows``,
``clutter``, ``start-state`` or ``bend``; each episode gets its own noise seed and, where the family keeps
the base's flow, optionally a uniform flow offset within the robust set's bound. Every
episode is valid: start and goal clear, and the route planner finds a route for the hull.

Episodes are independent and deterministic given ``(family, seed, index)``. They run
through joblib (processes, or a Dask cluster) and are appended, as they finish,
to ``episodes.jsonl``: one JSON line per episode (its family, and the resolved scenario it
ran, from which :func:`episode_scenario` or ``asv-safety run --from DIR --episode N`` repeats
it), written by one ``write`` on a file opened for appending, then fsync'ed. The file is never
rewritten: an interrupted campaign keeps every finished episode, a line cut by a kill is
ended with a newline before the next append and ignored when read, and
``resume`` runs only the missing episodes.

When a campaign starts, ``manifest.json`` records what its episodes depend on
(the resolved scenario's SHA-256, the mode, the family, the seed,
the estimator, the flow offset, ``t_max`` and the package version). ``resume``
refuses any difference with a :class:`~asv_safety.errors.ConfigError` and leaves
the directory untouched.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from . import _checks as check
from . import limits
from ._files import atomic_write_text, check_output_dir
from ._parallel import call_in_worker, replay
from .campaign_store import (
    CAMPAIGN_FILES,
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
from .families import ALIASES, DEFAULT_FAMILY, check_family, generate
from .families.episode import MAX_TRIES
from .scenario import Scenario, scenario_from_dict, scenario_to_dict

__all__ = ["EPISODES", "FAMILY", "MANIFEST", "generate_episode", "episode_scenario", "run_episode", "run_campaign",
           "aggregate", "aggregate_markdown", "campaign_manifest", "check_manifest", "read_episodes", "scenario_hash",
           "scenario_to_dict"]


def generate_episode(base: Scenario, index: int, seed: int = 0, flow_offset: float = 0.0,
                     max_tries: int = MAX_TRIES, family: str = DEFAULT_FAMILY) -> Scenario:
    """The ``index``-th randomized scenario of a campaign of ``family`` (deterministic).

    See :func:`asv_safety.families.generate` and ``docs/reliability.md`` (Campaigns).

    Raises
    ------
    ConfigError
        When the family is unknown or does not fit ``base`` (``field = "--family"``), or when no
        feasible episode is found in ``max_tries`` draws.
    """
    return generate(base, index, seed, family=family, flow_offset=flow_offset, max_tries=max_tries)


def run_episode(base: Scenario, mode: str, index: int, seed: int, flow_offset: float = 0.0,
                t_max: float | None = None, family: str = DEFAULT_FAMILY) -> dict[str, Any]:
    """Generate and simulate one episode; its summary record (JSON-able).

    The record's ``scenario_data`` is the scenario as it ran (the mode, noise seed and ``t_max``
    included), so that the episode can be repeated alone (:func:`episode_scenario`).
    """
    from .io import resolved_scenario_data
    from .simulation import simulate

    family = check_family(base, family, flow_offset)
    sc = generate_episode(base, index, seed, flow_offset, family=family)
    res = simulate(sc, mode=mode, t_max=t_max)
    rec = res.summary()
    rec.update({"episode": index, "family": family, "campaign_seed": seed,
                "episode_seed": sc.simulation.seed, "solve_ms": [round(float(v), 4) for v in res.solve_ms],
                "scenario_data": resolved_scenario_data(res)})
    return json.loads(json.dumps(rec, default=float))


def episode_scenario(out_dir: str | Path, index: int) -> Scenario:
    """The scenario episode ``index`` of the campaign in ``out_dir`` ran (its mode, seed and ``t_max``).

    Raises
    ------
    ConfigError
        When the campaign holds no such episode.
    """
    path = Path(out_dir) / EPISODES
    for rec in read_episodes(path):
        if rec["episode"] == index and isinstance(rec.get("scenario_data"), dict):
            return scenario_from_dict(rec["scenario_data"], source=f"{path} episode {index}")
    raise ConfigError(f"{path} holds no finished episode {index}", field="episode")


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
                 backend: str = "loky", scheduler: str | None = None, progress: bool = True,
                 family: str = DEFAULT_FAMILY) -> dict[str, Any]:
    """Run (or resume) a campaign of ``family``; writes ``manifest.json``, ``episodes.jsonl``,
    ``aggregate.json`` and ``aggregate.md``.

    Raises
    ------
    ConfigError
        On bad arguments; for an unknown family or one that does not fit ``base`` (``field =
        "--family"``), before anything is written; when ``out_dir`` already holds episodes and
        ``resume`` is false; when ``resume`` finds a campaign started with other settings
        (:func:`check_manifest`), which it leaves untouched.
    """
    from joblib import Parallel, delayed, parallel_config

    _check_arguments(base, episodes, jobs, seed, flow_offset, t_max)
    family = check_family(base, family, flow_offset)
    out = check_output_dir(out_dir, "out", files=CAMPAIGN_FILES)
    done = prepare(out, campaign_manifest(base, mode, seed, flow_offset, t_max, family), resume)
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
                delayed(call_in_worker)(parent, run_episode, base, mode, i, seed, flow_offset, t_max, family)
                for i in todo)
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
        "family": _family(recs),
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


def _family(records: list[dict[str, Any]]) -> str:
    """The records' family (older records name none: the paper family; several are joined by commas)."""
    names = {str(ALIASES.get(f, f)) for f in (r.get("family", DEFAULT_FAMILY) for r in records)}
    return ",".join(sorted(names))


def _least(records: list[dict[str, Any]], key: str) -> float | None:
    """The smallest value of ``key`` over the records that have it (older records may not)."""
    return min((r[key] for r in records if r.get(key) is not None), default=None)


TIMING_KEYS = ("solve_ms_p50", "solve_ms_p95", "solve_ms_p99")
"""Aggregate fields that depend on the machine's speed (not reproducible across runs)."""


def aggregate_markdown(agg: dict[str, Any]) -> str:
    """The aggregate as a one-row markdown table."""
    keys = ["mode", "family", "episodes", "violation_rate", "success_rate", "time_to_goal_median",
            "min_clearance_obstacle", "min_clearance_border", "min_h_obstacle", "min_h_border", "slack_rate",
            "fallback_rate", "solve_ms_p50", "solve_ms_p95", "solve_ms_p99"]

    def f(v: Any) -> str:
        return "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

    return ("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n| "
            + " | ".join(f(agg.get(k)) for k in keys) + " |\n")
