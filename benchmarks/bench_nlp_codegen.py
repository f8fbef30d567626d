"""Benchmark: the filter's nominal NLP on compiled functions against the interpreted ones, side by side.

Two ``filter`` controllers of the paper scenario, one built with the NLP solvers on compiled
functions (the default) and one with ``ASV_SAFETY_COMPILE_NLP=0``, step through the same recorded
states of a ``filter`` run, in order (so their warm starts evolve as in closed loop), alternating
which of the two goes first at each state. Reported: the nominal's solve (the ``nlpsol`` call) and
the whole step, medians and 95th percentiles, and the largest difference between the two
controllers' inputs (0 when the answers agree to the last bit).

With ``--docs`` the section "Compiled NLP solvers" of ``docs/performance.md`` is replaced (or
appended); the other benchmarks keep it when they rewrite the page.

Run: ``python benchmarks/bench_nlp_codegen.py [--every 2] [--docs]``
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from asv_safety import load_scenario, make_controller
from asv_safety._files import write_section
from asv_safety.bench import record_states

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Compiled NLP solvers (the filter's nominal)"


def build(scenario, compiled: bool):
    """A ``filter`` controller with its NLP solvers compiled or interpreted."""
    before = os.environ.get("ASV_SAFETY_COMPILE_NLP")
    os.environ["ASV_SAFETY_COMPILE_NLP"] = "1" if compiled else "0"
    try:
        return make_controller(scenario, "filter")
    finally:
        if before is None:
            del os.environ["ASV_SAFETY_COMPILE_NLP"]
        else:
            os.environ["ASV_SAFETY_COMPILE_NLP"] = before


def replay(scenario, every: int) -> dict[str, np.ndarray]:
    X, W = record_states(scenario)
    ctrls = {"compiled": build(scenario, True), "interpreted": build(scenario, False)}
    out = {f"{k}_{m}": [] for k in ctrls for m in ("step", "nlp")}
    diff = 0.0
    for i, k in enumerate(range(0, len(X), every)):
        order = ("compiled", "interpreted") if i % 2 == 0 else ("interpreted", "compiled")
        u = {}
        for name in order:
            t0 = time.perf_counter()
            u[name], info = ctrls[name].step(X[k], W[k])
            out[f"{name}_step"].append(1e3 * (time.perf_counter() - t0))
            out[f"{name}_nlp"].append(1e3 * info.extras.get("nlp_time", np.nan))
        diff = max(diff, float(np.max(np.abs(np.asarray(u["compiled"]) - np.asarray(u["interpreted"])))))
    return {**{k: np.asarray(v) for k, v in out.items()}, "diff": np.array(diff)}


def markdown(r: dict[str, np.ndarray], every: int) -> str:
    def cell(a: np.ndarray) -> str:
        a = a[np.isfinite(a)]
        return f"{np.median(a):.3f} / {np.percentile(a, 95):.3f}"

    ratio = np.nanmedian(r["interpreted_nlp"]) / np.nanmedian(r["compiled_nlp"])
    return "\n".join([
        SECTION, "",
        f"Produced by `benchmarks/bench_nlp_codegen.py` on {time.strftime('%Y-%m-%d')}, Python "
        f"{platform.python_version()}, {platform.machine()}: two `filter` controllers of the paper scenario, "
        f"one with its NLP solvers on compiled functions (the default), one with `ASV_SAFETY_COMPILE_NLP=0`, "
        f"fed the same recorded states (every {every}. state, {len(r['compiled_step'])} steps), alternating "
        "which goes first.", "",
        "| NLP functions | nominal's solve median / p95 (ms) | whole step median / p95 (ms) |",
        "|---|---|---|",
        f"| compiled (`-O1 -ffp-contract=off`) | {cell(r['compiled_nlp'])} | {cell(r['compiled_step'])} |",
        f"| interpreted | {cell(r['interpreted_nlp'])} | {cell(r['interpreted_step'])} |", "",
        f"Interpreted / compiled, the nominal's solve medians: {ratio:.2f}. Largest difference between the two "
        f"controllers' inputs: {float(r['diff']):.1e} N.", ""])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=2)
    parser.add_argument("--docs", action="store_true", help="replace the section in docs/performance.md")
    args = parser.parse_args(argv)
    section = markdown(replay(load_scenario(ROOT / "configs" / "paper.toml"), args.every), args.every)
    print(section)
    if args.docs:  # kept by the other benchmarks when they rewrite the page
        write_section(ROOT / "docs" / "performance.md", section)


if __name__ == "__main__":
    main()
