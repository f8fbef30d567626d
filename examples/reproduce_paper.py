"""Reproduce the paper's comparison and write its page (``results.md``).

Runs ``compare`` on ``configs/paper.toml``: every mode, plus the paper's conventional
non-robust baseline that does not know the flow (``mpc-cbf`` with
``controller.flow_model = "none"``), all on the same seed. Writes the runs and figures to
``results/paper-compare/`` and the page, with the table and a reading derived from the
numbers, to ``results/paper-compare/results.md``. Only ``--update-docs`` rewrites the
tracked ``docs/results.md``.

Run: ``python examples/reproduce_paper.py [--seed 0] [--jobs 2] [--out results/paper-compare] [--update-docs]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from asv_safety import MODES, load_scenario
from asv_safety.compare import COMPARISON_COLUMNS, Variant, compare, comparison_row, format_cell, parse_variant
from asv_safety.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "results.md"

NO_FLOW = Variant("mpc-cbf", ("controller.flow_model=none",), label="mpc-cbf-noflow")
"""The paper's Fig. 3 baseline: a conventional MPC-DCBF whose predictions ignore the flow."""

ALONE = Variant("rmpc-cbf", ('controller.shield="fallback"',), label="rmpc-cbf-alone")
"""The paper's RMPC-CBF, its answers applied as they are (only its fallback ladder meets the certificate)."""

PAPER_HULL = tuple(Variant(mode, ('vessel.hull="circle"',), label=f"{mode}-circle") for mode in ("rmpc-cbf", "filter"))
"""The paper's RMPC-CBF and the filter with the paper's hull model, one circle of half the diagonal."""

LABELS = {"mpc": "nominal MPC, no barriers",
          "mpc-cbf": "non-robust MPC-DCBF predicting with the flow estimate",
          NO_FLOW.label: "non-robust MPC-DCBF that does not know the flow (paper Fig. 3)",
          "rmpc-hard": "RMPC, hard state constraints (paper Fig. 5)",
          "rmpc-cbf": "RMPC-CBF, each answer through the certificate (the default)",
          ALONE.label: "the paper's RMPC-CBF, its answers as they are (paper Fig. 4)",
          "filter": "tracking MPC + robust CBF safety filter (this library)",
          PAPER_HULL[0].label: "RMPC-CBF with the paper's hull, one circle of half the diagonal",
          PAPER_HULL[1].label: "the safety filter with the paper's one circle"}

COLUMNS = [c for c in COMPARISON_COLUMNS[1:] if c not in ("slack_max",)]


def _f(v, nd=3, key=""):
    return format_cell(v, f".{nd}f", bad=key == "stalled")


def _outcome(r: dict) -> str:
    return f"reaches the goal in {_f(r['time_to_goal'], 1)} s" if r["reached_goal"] else "does not reach the goal"


def _safety(r: dict) -> str:
    clear = (f"least clearance {_f(r['min_clearance_obstacle'])} m to an obstacle, "
             f"{_f(r['min_clearance_border'])} m to a bank")
    return f"stays safe ({clear})" if r["safe"] else f"**violates** a barrier ({clear})"


def reading(rows: dict[str, dict]) -> list[str]:
    """Statements derived from the measured rows, one per question of the paper."""
    out = []
    if NO_FLOW.label in rows:
        r = rows[NO_FLOW.label]
        known = f"; with the flow estimate in its predictions, `mpc-cbf` {_safety(rows['mpc-cbf'])}" \
            if "mpc-cbf" in rows else ""
        out.append(f"- Does the non-robust MPC that ignores the flow violate, as the paper's Fig. 3 shows? "
                   f"`{NO_FLOW.label}` {_safety(r)} and {_outcome(r)}{known}.")
    if "mpc" in rows:
        out.append(f"- The plain `mpc` without barriers {_safety(rows['mpc'])}.")
    paper_cbf = ALONE.label if ALONE.label in rows else "rmpc-cbf"  # the paper's method, for its questions
    if "rmpc-hard" in rows and paper_cbf in rows:
        out.append("- Does RMPC with hard constraints touch the banks (Fig. 5)? "
                   f"`rmpc-hard` {_safety(rows['rmpc-hard'])}; RMPC-CBF keeps "
                   f"{_f(rows[paper_cbf]['min_clearance_border'])} m from a bank.")
    if ALONE.label in rows:
        r = rows[ALONE.label]
        out.append(f"- Is RMPC-CBF safe, as the paper claims (Fig. 4)? `{ALONE.label}` {_safety(r)} and "
                   f"{_outcome(r)}, at a median {r['solve_ms_median']:.1f} ms per step.")
    if "rmpc-cbf" in rows:
        r = rows["rmpc-cbf"]
        out.append(f"- With each answer through the certificate (the default), `rmpc-cbf` {_safety(r)} and "
                   f"{_outcome(r)}, at a median {r['solve_ms_median']:.1f} ms per step; the certificate changed "
                   f"{r['modified_steps']} of its {r['steps']} inputs.")
    if "filter" in rows:
        r = rows["filter"]
        faster = (f" ({rows[paper_cbf]['solve_ms_median'] / r['solve_ms_median']:.1f}x faster than RMPC-CBF)"
                  if paper_cbf in rows else "")
        out.append(f"- The safety filter {_safety(r)}, {_outcome(r)}, at a median {r['solve_ms_median']:.1f} ms "
                   f"per step{faster}.")
    for v in PAPER_HULL:
        if v.label in rows:
            out.append(f"- With the paper's one circle, `{v.label}` {_safety(rows[v.label])} and "
                       f"{_outcome(rows[v.label])}.")
    return out


def page(rows: dict[str, dict], scenario_name: str, estimator: bool, seed: int, out_rel: Path) -> str:
    """The markdown of ``results.md``."""
    lines = [
        "# Reproducing the paper's comparison",
        "",
        f"Generated by `examples/reproduce_paper.py` from `{scenario_name}.toml` (seed {seed}, estimator "
        f"{'on' if estimator else 'off'}). Regenerate with `.venv/bin/python examples/reproduce_paper.py "
        "--update-docs`; the figures are written to "
        f"`{out_rel}/` (generated output, not committed):",
        "",
        f"- `{out_rel}/trajectories.png`: the true trajectories on the channel with the flow, a zoom on the "
        "tightest passage and each run's least clearance over time (the paper's Figs. 3–5);",
        f"- `{out_rel}/speed_thrust.png`: speed and the three thrusts over time (the paper's Fig. 6);",
        f"- `{out_rel}/<run>/`: each run as `asv-safety run` writes it.",
        "",
        "| run | what | " + " | ".join(COLUMNS) + " |",
        "|---|---|" + "---|" * len(COLUMNS),
    ]
    for m, r in rows.items():
        lines.append(f"| `{m}` | {LABELS.get(m, '')} | " + " | ".join(_f(r[k], key=k) for k in COLUMNS) + " |")
    lines += [
        "",
        "Safe means every barrier satisfies `h >= 0` at every sample of the true (plant) trajectory; a run is a "
        "`success` only when it is safe and reaches the goal. Clearances are in metres: from the hull model the "
        "barriers use (the three circles of radius 0.255 m along the centre line `configs/paper.toml` names; "
        "for the `-circle` runs the paper's one circle of radius `r_a`, half the diagonal) to an obstacle's edge "
        "and to a bank. "
        "`min_h_obstacle` is the obstacle barrier `|q - c|^2 / (r + rho)^2 - 1` (dimensionless; `q` a circle's "
        "centre, `rho` its radius, the least over the circles), `min_h_border` the border barrier (m). Control "
        "effort is `sum |F|^2 dt` (N^2 s), input roughness `sum |F_k+1 - F_k|^2` (N^2). Solve times are the "
        "wall time of the whole control step (ms).",
        "",
        "## Reading",
        "",
        *reading(rows),
        "",
        "The library's modes are not tuned to make a baseline fail: every run uses the scenario's costs, horizon, "
        "DCBF rates and reference; the two `mpc-cbf` rows differ only in the flow their predictions use. Where "
        "our baselines do better than the paper's, the likely reason is the planned-route reference (the paper "
        "regulates to the goal).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "configs" / "paper.toml"))
    default_runs = [m for mode in MODES for m in ([mode, f"{NO_FLOW.mode}:{NO_FLOW.settings[0]}"]
                                                  if mode == NO_FLOW.mode else [mode])]
    default_runs.insert(default_runs.index("rmpc-cbf"), f"{ALONE.mode}:{ALONE.settings[0]}")
    default_runs += [f"{v.mode}:{v.settings[0]}" for v in PAPER_HULL]
    parser.add_argument("--modes", default=",".join(default_runs),
                        help="runs, each MODE or MODE:TABLE.KEY=VALUE (the no-flow baseline by default too)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--t-max", type=float, default=None)
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes")
    parser.add_argument("--out", default=str(ROOT / "results" / "paper-compare"))
    parser.add_argument("--docs", default=None, help="where to write the page (default: <out>/results.md)")
    parser.add_argument("--update-docs", action="store_true", help=f"write the page to {DOCS.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    named = {(v.mode, v.settings): v for v in (NO_FLOW, ALONE, *PAPER_HULL)}
    runs = [named.get((v.mode, v.settings), v) for v in (parse_variant(m) for m in args.modes.split(","))]
    results = compare(scenario, runs, seed=args.seed, out_dir=args.out, t_max=args.t_max, jobs=args.jobs,
                      progress=True)
    rows = {}
    for r in results:
        summary = r.summary()
        rows[r.name] = {**comparison_row(r), "modified_steps": summary["modified_steps"], "steps": summary["steps"]}
    out_rel = Path(args.out).resolve()
    try:
        out_rel = out_rel.relative_to(ROOT)
    except ValueError:
        pass
    text = page(rows, scenario.name, scenario.estimator.enabled, args.seed, out_rel)
    target = DOCS if args.update_docs else Path(args.docs) if args.docs else Path(args.out) / "results.md"
    atomic_write_text(target, text)
    print(text)
    print(f"-> {target}")
    return rows


if __name__ == "__main__":
    main()
