"""Speed measurements on recorded states, side by side in one run.

The paper scenario is simulated once with the ``filter`` mode (estimator off)
to record its states. Every controller then replays the same states in order,
so warm starts behave as in closed loop, and is timed per step. The filter's
QPs captured during the replay are re-solved by every QP backend, so the
backends are compared on identical problems. Times are wall-clock; medians and
95th percentiles are reported, and ratios are taken between numbers measured in
the same run.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from ._files import atomic_write_text
from .control import make_controller
from .control.qp import QpProblem
from .control.qp_backends import available_backends, make_backend
from .scenario import Scenario
from .simulation import simulate

__all__ = ["record_states", "run_benchmark", "performance_markdown"]

QP_BACKENDS = ["qpsolvers:daqp", "qpsolvers:quadprog", "qpsolvers:proxqp", "qpsolvers:piqp", "qpsolvers:osqp",
               "qpsolvers:clarabel", "osqp", "cvxpy", "cvxpy:CLARABEL"]


def _stats(ms: list[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(ms, dtype=float)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "max_ms": float(np.max(a)),
            "n": int(a.size)}


def record_states(scenario: Scenario, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States and flow estimates seen by the controller in a ``filter`` run, shapes (K, 6) and (K, 2)."""
    res = simulate(scenario, mode="filter", seed=seed)
    return res.x_hat[: res.steps], res.w_hat[: res.steps]


def _replay(scenario: Scenario, mode: str, X: np.ndarray, W: np.ndarray, every: int = 1,
            ctrl: Any = None) -> dict[str, Any]:
    """Step a fresh controller (or ``ctrl``) through the recorded states; per-step wall times (ms) of complete
    solves.
    """
    ctrl = make_controller(scenario, mode) if ctrl is None else ctrl
    step_ms, nlp_ms, qps = [], [], []
    idx = range(0, len(X), every)
    for k in idx:
        t0 = time.perf_counter()
        _, info = ctrl.step(X[k], W[k])
        step_ms.append(1e3 * (time.perf_counter() - t0))
        nlp_ms.append(1e3 * info.extras.get("nlp_time", np.nan))
        fr = getattr(ctrl, "last_result", None)
        if fr is not None:
            qp = fr.qp
            if qp is None and fr.rows is not None:  # certified without a QP: the QP of its linearization
                z_lin = np.concatenate([np.asarray(fr.u_linearization).ravel(), fr.p_star])
                qp = ctrl.filter.problem(fr.rows, fr.u_nominal, z_lin, relaxed=False)
            qps.append((qp, 1e3 * fr.data_time / fr.iterations))
    return {"step_ms": step_ms, "nlp_ms": nlp_ms, "qps": qps, "states": list(idx)}


def _grid_vs_vertices(scenario: Scenario, X: np.ndarray, W: np.ndarray, every: int) -> dict[str, Any]:
    """The min-max over the 400-point grid against its 4 corners (same optimum): step and solve times, with
    IPOPT and with the SQP to convergence; the ratios are of the solves (the certificate is in both steps).
    """
    out: dict[str, Any] = {"every": every}
    for method, minmax in itertools.product(("converged", "sqp"), ("vertices", "grid")):
        c = dataclasses.replace(scenario.controller, minmax=minmax, method=method)
        run = _replay(scenario.replace(controller=c), "rmpc-cbf", X, W, every)
        out[f"{method}_{minmax}"] = {"step": _stats(run["step_ms"]), "solve": _stats(run["nlp_ms"])}
    for method in ("converged", "sqp"):
        out[f"ratio_grid_over_vertices_{method}"] = (out[f"{method}_grid"]["solve"]["median_ms"]
                                                     / out[f"{method}_vertices"]["solve"]["median_ms"])
    return out


def _ratios(report: dict[str, Any], dt: float) -> dict[str, float]:
    """The ratios of medians measured in this run."""
    f_med = report["filter_step"]["median_ms"]
    ratios = {
        "rmpc-cbf_over_filter": report["rmpc-cbf_step"]["median_ms"] / f_med,
        "rmpc-cbf_nominal-prediction_over_filter": report["rmpc-cbf_nominal-prediction_step"]["median_ms"] / f_med,
        "filter_over_mpc": f_med / report["mpc_step"]["median_ms"],
        "converged_nominal_over_rti": report["nominal_mpc_converged"]["median_ms"]
        / report["nominal_mpc_rti"]["median_ms"],
        "filter_converged_over_filter_rti": report["filter_converged_step"]["median_ms"]
        / report["filter_rti_step"]["median_ms"],
        "control_period_over_filter": 1e3 * dt / f_med,
    }
    for method, form in itertools.product(("rti", "sqp"), ("nominal", "vertices")):
        r = report["rmpc-cbf_rti"][f"{method}_{form}"]
        ratios[f"rmpc-cbf_{form}_ipopt_over_{method}_solve"] = r["converged_solve"]["median_ms"] / r["solve"][
            "median_ms"]
    if "median_ms" in report.get("do_mpc", {}):
        rmpc_med = report["rmpc-cbf_step"]["median_ms"]
        ratios["do_mpc_over_rmpc-cbf"] = report["do_mpc"]["median_ms"] / rmpc_med
        ratios["do_mpc_over_filter"] = report["do_mpc"]["median_ms"] / f_med
        # the peer's multi-stage problem has one scenario per corner: closest to the robust form
        for method, form in itertools.product(("rti", "sqp"), ("nominal", "vertices")):
            name = "paper-form" if form == "nominal" else "robust"
            ratios[f"do_mpc_over_rmpc-cbf_{name}_{method}_solve"] = (
                report["do_mpc"]["median_ms"] / report["rmpc-cbf_rti"][f"{method}_{form}"]["solve"]["median_ms"])
    return ratios


class _Beside:
    """The real-time iterations answer; the converged NLP solves each same problem beside them, not applied.

    Records the relative cost gap ``(J_rti - J*) / |J*|`` of every answer of the iterations (not of their
    fallback) and the converged solve's wall time.
    """

    def __init__(self, rti: Any) -> None:
        self.rti, self.gaps, self.converged_ms = rti, [], []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.rti, name)

    def solve(self, *args: Any, **kwargs: Any) -> Any:
        res = self.rti.solve(*args, **kwargs)
        ref = self.rti.converged.solve(*args, **{**kwargs, "warm": True})
        self.converged_ms.append(1e3 * ref.solve_time)
        own = "SQP step" in res.native_status and "after the iterations" not in res.native_status
        if res.found and ref.found and own:
            self.gaps.append((res.cost - ref.cost) / max(abs(ref.cost), 1e-12))
        return res


def _rmpc_rti(scenario: Scenario, X: np.ndarray, W: np.ndarray, every: int) -> dict[str, Any]:
    """``rmpc-cbf`` with ``controller.method = "rti"`` and ``"sqp"``, paper form and robust predictions: step and
    solve times, and the converged IPOPT on the very problems the iterations solved, with the cost gap.
    """
    out: dict[str, Any] = {"iterations": scenario.controller.rti_iterations}
    for method, form in itertools.product(("rti", "sqp"), ("nominal", "vertices")):
        sc = scenario.replace(controller=dataclasses.replace(scenario.controller, method=method,
                                                             robust_prediction=form))
        plain = _replay(sc, "rmpc-cbf", X, W, every)
        ctrl = make_controller(sc, "rmpc-cbf")
        beside = _Beside(ctrl.problem)
        ctrl.problem = beside
        _replay(sc, "rmpc-cbf", X, W, every, ctrl=ctrl)
        gaps = np.asarray(beside.gaps)
        out[f"{method}_{form}"] = {"step": _stats(plain["step_ms"]), "solve": _stats(plain["nlp_ms"]),
                     "converged_solve": _stats(beside.converged_ms),
                     "cost_gap": {"median": float(np.median(gaps)), "p95": float(np.percentile(gaps, 95)),
                                  "max": float(np.max(gaps)), "min": float(np.min(gaps)), "n": int(gaps.size)},
                     "steps": len(plain["step_ms"])}
    return out


def _time_qp_backends(qps: list[QpProblem], repeats: int = 3) -> dict[str, Any]:
    out: dict[str, Any] = {}
    installed = set(available_backends())
    reference = None
    for name in [b for b in QP_BACKENDS if b in installed]:
        be = make_backend(name)
        be.solve(qps[0])  # first solve builds (cvxpy) or sets up (osqp); not timed
        times, xs = [], []
        for qp in qps:
            best = np.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                sol = be.solve(qp)
                best = min(best, time.perf_counter() - t0)
            times.append(1e3 * best)
            xs.append(sol.x)
        if reference is None:
            reference = xs
        # the QPs differ in size (the rows, and the slacks with them, follow the plan): compare QP by QP
        diff = max(float(np.nanmax(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(xs, reference, strict=True))
        out[name] = {**_stats(times), "max_abs_diff_to_daqp": diff}
    return out


def run_benchmark(scenario: Scenario, *, every: int = 2, grid_every: int = 20, include_grid: bool = True,
                  include_peer: bool = True, seed: int = 0) -> dict[str, Any]:
    """Measure everything on the same recorded states; returns a JSON-able dict."""
    X, W = record_states(scenario, seed)
    report: dict[str, Any] = {
        "scenario": scenario.name, "states": int(len(X)), "every": every,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "date": time.strftime("%Y-%m-%d"),
    }
    flt = _replay(scenario, "filter", X, W, every)
    report["filter_step"] = _stats(flt["step_ms"])
    report["nominal_mpc"] = _stats(flt["nlp_ms"])
    report["filter_qp_data"] = _stats([d for _, d in flt["qps"]])
    other = "rti" if scenario.filter.nominal == "converged" else "converged"
    alt = _replay(scenario.replace(filter=dataclasses.replace(scenario.filter, nominal=other)), "filter", X, W, every)
    runs = {scenario.filter.nominal: (flt, report["filter_step"]), other: (alt, _stats(alt["step_ms"]))}
    report["filter_rti_step"], report["nominal_mpc_rti"] = runs["rti"][1], _stats(runs["rti"][0]["nlp_ms"])
    report["filter_converged_step"] = runs["converged"][1]
    report["nominal_mpc_converged"] = _stats(runs["converged"][0]["nlp_ms"])
    report["filter_nominal"], report["rti_iterations"] = scenario.filter.nominal, scenario.filter.rti_iterations
    report["filter_free_steps"] = "feedback" if scenario.filter.ancillary else "open loop"
    qps = [q for q, _ in flt["qps"] if q is not None]
    report["qp"] = {"variables": qps[0].n, "rows": qps[0].m, "backends": _time_qp_backends(qps)}
    for mode in ("mpc", "mpc-cbf", "rmpc-hard", "rmpc-cbf"):
        report[f"{mode}_step"] = _stats(_replay(scenario, mode, X, W, every)["step_ms"])
    # rmpc-cbf: nominal vs robust predictions, and grid vs vertices, on the same sparse subset of states
    nominal_pred = scenario.replace(controller=dataclasses.replace(scenario.controller, robust_prediction="nominal"))
    report["rmpc-cbf_nominal-prediction_step"] = _stats(_replay(nominal_pred, "rmpc-cbf", X, W, every)["step_ms"])
    if include_grid:
        report["rmpc-cbf_minmax_subset"] = _grid_vs_vertices(nominal_pred, X, W, grid_every)
    report["rmpc-cbf_rti"] = _rmpc_rti(scenario, X, W, every)
    if include_peer:
        try:
            from .peer_do_mpc import replay_do_mpc
        except ImportError as exc:
            report["do_mpc"] = {"skipped": f"do-mpc not installed ({exc}); pip install 'asv_safety[bench]'"}
        else:
            report["do_mpc"] = _stats(replay_do_mpc(scenario, X, W, every))
    report["ratios"] = _ratios(report, scenario.controller.dt)
    return report


def _row(name: str, s: dict[str, Any]) -> str:
    return f"| {name} | {s['median_ms']:.3f} | {s['p95_ms']:.3f} | {s['max_ms']:.3f} | {s['n']} |"


def performance_markdown(report: dict[str, Any]) -> str:
    """``docs/performance.md`` from a benchmark report."""
    L = [
        "# Performance",
        "",
        f"Produced by `benchmarks/bench_filter.py` (also `asv-safety bench`) on {report['date']}, Python "
        f"{report['machine']['python']}, {report['machine']['processor']}, 2 cores, no GPU. All numbers come from "
        "one run: the controllers replay the same recorded states of the paper scenario "
        f"({report['states']} control steps of a `filter` run, every {report['every']}. state), in order, so warm "
        "starts behave as in closed loop. Wall-clock milliseconds per control step; the machine is shared and noisy, "
        "so medians and 95th percentiles are reported and ratios are taken within this run only.",
        "",
        "## Control steps",
        "",
        "| what | median (ms) | p95 (ms) | max (ms) | steps |",
        "|---|---|---|---|---|",
        _row(f"`filter`: whole control step (nominal MPC + linearization + QP; `nominal = "
             f"\"{report.get('filter_nominal', 'converged')}\"`, free steps in "
             f"{report.get('filter_free_steps', 'feedback')}: the default)", report["filter_step"]),
        _row("  QP data, one linearization (one CasADi call)", report["filter_qp_data"]),
        *_nominal_rows(report),
        _row("`mpc` (nominal only)", report["mpc_step"]),
        _row("`mpc-cbf` (IPOPT)", report["mpc-cbf_step"]),
        _row("`rmpc-hard` (IPOPT, 4 vertices, robust predictions)", report["rmpc-hard_step"]),
        _row("`rmpc-cbf` (IPOPT, 4 vertices, robust predictions, the default)", report["rmpc-cbf_step"]),
        _row("`rmpc-cbf` with nominal prediction (the paper's form)", report["rmpc-cbf_nominal-prediction_step"]),
    ]
    if "do_mpc" in report and "median_ms" in report["do_mpc"]:
        L.append(_row("do-mpc multi-stage MPC-DCBF (4 vertex scenarios, n_robust = 1)", report["do_mpc"]))
    L += ["", "Ratios (medians, same run):", ""]
    for k, v in report["ratios"].items():
        L.append(f"- `{k}`: {v:.2f}")
    if "do_mpc" in report and "skipped" in report["do_mpc"]:
        L.append(f"- do-mpc peer: {report['do_mpc']['skipped']}")
    L += _budget_section(report)
    if "rmpc-cbf_minmax_subset" in report:
        L += _grid_section(report["rmpc-cbf_minmax_subset"])
    if "rmpc-cbf_rti" in report:
        L += _rti_section(report["rmpc-cbf_rti"])
    q = report["qp"]
    title = f"## The filter's QP on every backend ({q['variables']} variables, {q['rows']} rows, the replay's QPs)"
    L += ["", title, "", "| backend | median (ms) | p95 (ms) | max (ms) | QPs | max abs diff to daqp |",
          "|---|---|---|---|---|---|"]
    for name, s in q["backends"].items():
        L.append(f"| `{name}` | {s['median_ms']:.3f} | {s['p95_ms']:.3f} | {s['max_ms']:.3f} | {s['n']} | "
                 f"{s['max_abs_diff_to_daqp']:.1e} |")
    L += ["", "Each QP is solved three times per backend and the fastest is kept, which removes scheduler noise "
          "from sub-millisecond solves. The first solve of each backend, which builds the cvxpy problem or sets up "
          "OSQP, is not timed. The default backend is `qpsolvers:daqp`, the fastest exact one. "
          "`cvxpy` (DPP + OSQP with tight tolerances and polishing) is the readable reference formulation.", ""]
    return "\n".join(L)


def _budget_section(r: dict[str, Any]) -> list[str]:
    """The step-time budgets the project holds itself to, against this run (medians unless said)."""
    if "rmpc-cbf_rti" not in r or "median_ms" not in r.get("do_mpc", {}):
        return []
    t = r["rmpc-cbf_rti"]
    paper = min(t["sqp_nominal"]["solve"]["median_ms"], t["sqp_nominal"]["converged_solve"]["median_ms"])
    robust = min(t["sqp_vertices"]["solve"]["median_ms"], t["sqp_vertices"]["converged_solve"]["median_ms"])
    rows = [("`filter` whole step (ms)", r["filter_step"]["median_ms"], "<=", 2.0),
            ("`filter` whole step, p95 (ms)", r["filter_step"]["p95_ms"], "<=", 3.0),
            ("do-mpc / `filter`", r["do_mpc"]["median_ms"] / r["filter_step"]["median_ms"], ">=", 40.0),
            ("`rmpc-cbf` paper form, fastest converged solve (ms)", paper, "<=", 10.0),
            ("`rmpc-cbf` paper form by `\"rti\"` (ms)", t["rti_nominal"]["solve"]["median_ms"], "<=", 5.0),
            ("... its largest relative cost gap", t["rti_nominal"]["cost_gap"]["max"], "<=", 1e-3),
            ("do-mpc / `rmpc-cbf` paper form, fastest converged", r["do_mpc"]["median_ms"] / paper, ">=", 10.0),
            ("`rmpc-cbf` robust predictions, fastest converged solve (ms)", robust, "<=", 20.0)]
    if "rmpc-cbf_minmax_subset" in r:
        rows.append(("grid / vertices, the fastest converged solver (SQP)",
                     r["rmpc-cbf_minmax_subset"]["ratio_grid_over_vertices_sqp"], ">=", 30.0))
    L = ["", "## Against the step-time budgets", "", "| what | budget | this run | met |", "|---|---|---|---|"]
    for what, value, sense, bound in rows:
        met = value <= bound if sense == "<=" else value >= bound
        L.append(f"| {what} | {sense.replace('<=', '≤').replace('>=', '≥')} {bound:g} | {value:.3g} | "
                 f"{'yes' if met else '**no**'} |")
    return L


def _grid_section(g: dict[str, Any]) -> list[str]:
    """The grid-vs-vertices table: solve and step times of both sets, with IPOPT and with the SQP."""
    L: list[str] = []
    L += ["", f"## Grid vs vertices min-max (`rmpc-cbf`, nominal prediction, every {g['every']}. state)",
          "", "| solver | minmax | solve median / p95 (ms) | whole step median / p95 (ms) | steps |",
          "|---|---|---|---|---|"]
    for method, name in (("converged", "IPOPT"), ("sqp", "SQP to convergence (`method = \"sqp\"`)")):
        for minmax, what in (("vertices", "vertices (4 corners)"), ("grid", "grid (400 points, paper-literal)")):
            f = g[f"{method}_{minmax}"]
            L.append(f"| {name} | {what} | {f['solve']['median_ms']:.2f} / {f['solve']['p95_ms']:.2f} | "
                     f"{f['step']['median_ms']:.2f} / {f['step']['p95_ms']:.2f} | {f['solve']['n']} |")
    L += ["", f"Ratio grid / vertices of the solves' medians: IPOPT "
          f"{g['ratio_grid_over_vertices_converged']:.1f}, SQP {g['ratio_grid_over_vertices_sqp']:.1f}. Both "
          "sets give the same optimum; the test-suite checks cost and first input. The whole step adds the "
          "certificate, the same for both."]
    return L


def _rti_section(r: dict[str, Any]) -> list[str]:
    """The rmpc modes' real-time iterations against converged IPOPT on the same problems."""
    L = ["", "## `rmpc-cbf` by real-time iterations and by SQP to convergence (`controller.method`)",
         "", "| method | form | whole step median / p95 (ms) | iterations' solve median / p95 (ms) | IPOPT on the same "
         "problems median / p95 (ms) | IPOPT / iterations | cost gap median / p95 / max | answers compared |",
         "|---|---|---|---|---|---|---|---|"]
    names = {"nominal": "paper form (nominal prediction)", "vertices": "robust predictions (the default form)"}
    methods = {"rti": f"`\"rti\"` ({r['iterations']} SQP steps)", "sqp": "`\"sqp\"` (to convergence)"}
    for (method, what), (form, name) in itertools.product(methods.items(), names.items()):
        f = r[f"{method}_{form}"]
        g = f["cost_gap"]
        L.append(f"| {what} | {name} | {f['step']['median_ms']:.2f} / {f['step']['p95_ms']:.2f} | "
                 f"{f['solve']['median_ms']:.2f} / {f['solve']['p95_ms']:.2f} | "
                 f"{f['converged_solve']['median_ms']:.2f} / {f['converged_solve']['p95_ms']:.2f} | "
                 f"{f['converged_solve']['median_ms'] / f['solve']['median_ms']:.1f} | "
                 f"{g['median']:.1e} / {g['p95']:.1e} / {g['max']:.1e} | {g['n']} of {f['steps']} |")
    L += ["", "The cost gap is `(J - J*) / |J*|` of each answer of the iterations (not of their IPOPT fallback), "
          "`J*` the converged IPOPT optimum of the same problem (the same estimate, reference, previous input and "
          "margins), solved beside them and not applied; a negative gap is an answer whose rows are met only to the "
          "linearization's accuracy. The whole step includes the certificate every `rmpc-cbf` answer passes through "
          "(`controller.shield`, by default). IPOPT's times here are those of the iterations' own problems, "
          "warm-started from its previous solve of them; the control-step table above runs IPOPT's own closed "
          "loop over the states, whose problems (previous inputs, warm starts) differ."]
    return L


def _nominal_rows(report: dict[str, Any]) -> list[str]:
    """The two nominals' rows: the default's time inside its step, the other's step and its time inside it."""
    default = report.get("filter_nominal", "converged")
    what = {"converged": "sqpmethod/qrqp to convergence, warm-started; the nlpsol call",
            "rti": f"real-time iterations: {report.get('rti_iterations', 2)} Gauss-Newton steps, daqp; "
                   "prediction, residuals and QPs"}
    rows = [_row(f"  nominal tracking MPC inside it ({what[default]})", report[f"nominal_mpc_{default}"])]
    for other in ("converged", "rti"):
        if other != default:
            rows += [_row(f"`filter` with `nominal = \"{other}\"`: whole control step", report[f"filter_{other}_step"]),
                     _row(f"  nominal tracking MPC inside it ({what[other]})", report[f"nominal_mpc_{other}"])]
    return rows


def write_report(report: dict[str, Any], out_dir: str | Path, docs: str | Path | None = None) -> None:
    """``bench.json`` (and ``docs/performance.md`` when ``docs`` is given)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench.json", json.dumps(report, indent=2) + "\n")
    if docs is not None:
        text = performance_markdown(report)
        atomic_write_text(docs, text + _other_sections(Path(docs), text))


def _other_sections(docs: Path, text: str) -> str:
    """The ``## `` sections of the existing page that ``text`` does not write (another benchmark's), kept."""
    if not docs.exists():
        return ""
    def title(heading: str) -> str:  # a heading without its figures in parentheses
        return heading.split(" (")[0]

    ours = {title(line) for line in text.splitlines() if line.startswith("## ")}
    kept, keep = [], False
    for line in docs.read_text().splitlines():
        if line.startswith("## "):
            keep = title(line) not in ours
        if keep:
            kept.append(line)
    return ("\n" + "\n".join(kept) + "\n") if kept else ""
