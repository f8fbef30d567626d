"""Benchmark: generated C size, cold compile time and call time of the vessel's step and horizon functions.

Three functions, each interpreted and compiled (``asv_safety.control.codegen.compiled``), all called
through ``FastFunction`` (``Function.buffer``, no DM objects):

(a) the RK4 step with its Jacobians, ``(x, F, w) -> (x_next, A, B, E)`` (SX);
(b) an N-step rollout, ``step.mapaccum(N)``: an MX graph over the one step function, returning all
    N states and every step's A, B, E side by side (``A[:, 6k:6k+6]`` is step k's);
    also the same graph over the already compiled step (the MX virtual machine calls the library);
(c) the same rollout fully expanded to one SX function (``rollout.expand()``).

Compile times are cold: every build uses a fresh temporary cache directory and a fresh memo.
With ``--docs`` the section "Compiled functions" of ``docs/performance.md`` is replaced (or
appended); the rest of the file is left as it is.

Run: ``python benchmarks/bench_codegen.py [--horizon 30] [--calls 1000] [--docs]``
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from asv_safety._files import write_section
from asv_safety.control.codegen import FunctionMemo, compiled, find_compiler, generate_source
from asv_safety.control.fastcall import FastFunction
from asv_safety.model import CyberShipII

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Compiled functions"


def call_times(fn: ca.Function, inputs: list[np.ndarray], calls: int) -> tuple[float, float]:
    """Median and 95th percentile (microseconds) of ``calls`` FastFunction calls, after 20 warm-up calls."""
    fast = FastFunction(fn, copy=False)
    for _ in range(20):
        fast(*inputs)
    samples = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        fast(*inputs)
        samples[k] = time.perf_counter() - t0
    return float(np.median(samples) * 1e6), float(np.percentile(samples, 95) * 1e6)


def plain_call_median(fn: ca.Function, inputs: list[np.ndarray], calls: int) -> float:
    """Median (microseconds) of a plain ``fn(*inputs)`` call with the outputs converted to NumPy."""
    samples = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        [np.asarray(out) for out in fn(*inputs)]
        samples[k] = time.perf_counter() - t0
    return float(np.median(samples) * 1e6)


def max_difference(f: ca.Function, g: ca.Function, rng: np.random.Generator, draws: int, shapes) -> float:
    """Largest absolute difference between ``f`` and ``g`` outputs over random inputs."""
    ff, fg = FastFunction(f), FastFunction(g)
    worst = 0.0
    for _ in range(draws):
        args = random_inputs(rng, shapes)
        worst = max(worst, max(float(np.max(np.abs(a - b))) for a, b in zip(ff(*args), fg(*args), strict=True)))
    return worst


def random_inputs(rng: np.random.Generator, shapes) -> list[np.ndarray]:
    """A state near cruise, thrusts of a few newtons, a small flow force."""
    x_shape, f_shape, w_shape = shapes
    x = np.array([1.0, -2.0, 0.3, 0.5, 0.05, 0.1]) + 0.1 * rng.standard_normal(x_shape)
    return [x, 2.0 * rng.standard_normal(f_shape), 0.3 * rng.standard_normal(w_shape)]


def measure(label: str, fn: ca.Function, rng: np.random.Generator, calls: int) -> dict:
    """One row: C size, cold build, library size, interpreted and compiled call times, agreement."""
    t0 = time.perf_counter()
    source = generate_source(fn)
    t_gen = time.perf_counter() - t0
    memo = FunctionMemo()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        fast_fn = compiled(fn, cache_dir=tmp, memo=memo, enabled=True)
        t_build = time.perf_counter() - t0
        lib_bytes = sum(p.stat().st_size for p in Path(tmp).glob("*.so"))
        t0 = time.perf_counter()
        compiled(fn, cache_dir=tmp, memo=memo, enabled=True)  # the second controller: a memo hit
        t_again = time.perf_counter() - t0
        shapes = [fn.sparsity_in(i).shape if fn.size2_in(i) > 1 else (fn.size1_in(i),) for i in range(3)]
        inputs = random_inputs(rng, shapes)
        plain = plain_call_median(fn, inputs, calls)
        interp = call_times(fn, inputs, calls)
        comp = call_times(fast_fn, inputs, calls)
        diff = max_difference(fn, fast_fn, rng, 50, shapes)
    print(f"{label}: built in {t_build:.2f} s, calls {interp[0]:.1f} -> {comp[0]:.1f} us", flush=True)
    return {"label": label, "c_bytes": len(source.encode()), "gen_s": t_gen, "build_s": t_build,
            "lib_bytes": lib_bytes, "plain": plain, "again_s": t_again, "interp": interp, "compiled": comp,
            "diff": diff, "compiler_runs": memo.compiler_runs, "is_compiled": fast_fn is not fn}


def measure_graph_over_compiled_step(step: ca.Function, horizon: int, rng: np.random.Generator,
                                     calls: int) -> tuple[float, float]:
    """Call times of ``mapaccum`` over the compiled step, the graph itself interpreted."""
    graph = compiled(step).mapaccum("rollout_ext", horizon)
    inputs = random_inputs(rng, [(6,), (3, horizon), (2, horizon)])
    return call_times(graph, inputs, calls)


def compiler_version() -> str:
    """The first line of ``cc --version``."""
    command = find_compiler()
    if command is None:
        return "no compiler"
    out = subprocess.run([*command, "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0] if out.stdout else Path(command[0]).name


def markdown(rows: list[dict], graph_ext: tuple[float, float], horizon: int, calls: int, dt: float,
             load: float) -> str:
    """The "Compiled functions" section."""
    cc = compiler_version()
    lines = [
        SECTION, "",
        f"Produced by `benchmarks/bench_codegen.py` on {time.strftime('%Y-%m-%d')}, CasADi {ca.__version__}, "
        f"`{cc}` with `-O2 -fPIC -shared -ffp-contract=off`, Python {platform.python_version()}, "
        f"{platform.machine()}. The vessel's RK4 step with its Jacobians, dt = {dt:g} s, and a rollout of "
        f"N = {horizon} steps returning all states and every step's A, B, E. Call times in microseconds over "
        f"{calls} calls through `FastFunction` (`Function.buffer`, preallocated NumPy arrays); the plain "
        "call column is `fn(x, F, w)` with its outputs converted to NumPy, DM conversions included. Builds "
        "are cold (empty cache); a second build of the same structure in the same process only regenerates "
        "the C source to find its key (the memo then returns the loaded function).",
        "",
        "| function | C source (kB) | cold build (s) | second build (s) | library (kB) | interpreted, plain call "
        "median (us) | interpreted median / p95 (us) | compiled median / p95 (us) | max abs diff |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['label']} | {r['c_bytes'] / 1e3:.0f} | {r['build_s']:.2f} | {r['again_s']:.3f} | "
            f"{r['lib_bytes'] / 1e3:.0f} | {r['plain']:.1f} | {r['interp'][0]:.1f} / {r['interp'][1]:.1f} | "
            f"{r['compiled'][0]:.1f} / {r['compiled'][1]:.1f} | {r['diff']:.1e} |")
    step_row, graph_row, sx_row = rows
    lines += [
        f"| rollout: `mapaccum` graph interpreted over the compiled step | - | - | - | - | - | "
        f"{graph_ext[0]:.1f} / {graph_ext[1]:.1f} | - | - |",
        "",
        f"Medians in this run: compiled is faster than interpreted (both through `FastFunction`) by "
        f"{step_row['interp'][0] / step_row['compiled'][0]:.1f}x for the step, "
        f"{graph_row['interp'][0] / graph_row['compiled'][0]:.1f}x for the `mapaccum` rollout; "
        f"`FastFunction` is faster than a plain call of the interpreted step by "
        f"{step_row['plain'] / step_row['interp'][0]:.1f}x; expanded / `mapaccum`: C source "
        f"{sx_row['c_bytes'] / graph_row['c_bytes']:.1f}x, cold build "
        f"{sx_row['build_s'] / graph_row['build_s']:.1f}x, compiled call "
        f"{sx_row['compiled'][0] / graph_row['compiled'][0]:.2f}x. The load average was {load:.1f} on this "
        "shared machine: the 95th percentiles of the millisecond-long interpreted calls include preemptions.",
        "",
        "How to read it: the `mapaccum` rollout's C source holds the step once and a loop over the "
        "horizon, so it is barely larger than the step and compiles as fast; the expanded SX rollout "
        "repeats the step's expression N times and pays for it in source size and compile time. "
        "Build horizon functions as MX graphs over one step function (`step.mapaccum(N)` for a "
        "rollout, `step.map(N)` for independent evaluations), then compile the graph as a whole; "
        "keep `expand()` for the smallest functions. A graph built over an already compiled step "
        "cannot be compiled again as one library (the generated code would call a symbol of another "
        "library; the build refuses it and stays interpreted); interpreted, it still runs the step "
        "in C. A max abs diff of 0 means the compiled and interpreted results agree bit for bit. The "
        "libraries come from `asv_safety.control.codegen.compiled`, which keeps them in the user's cache "
        "directory (`$ASV_SAFETY_CACHE`, else `$XDG_CACHE_HOME/asv_safety` or `~/.cache/asv_safety`) and "
        "falls back to the interpreted function when `ASV_SAFETY_COMPILE=0`, without a compiler or when a "
        "build fails.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--calls", type=int, default=1000)
    parser.add_argument("--dt", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--docs", action="store_true", help="replace the section in docs/performance.md")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    step = CyberShipII().discrete_jacobians(args.dt)
    rollout = step.mapaccum("rollout", args.horizon)
    rollout_sx = rollout.expand()
    rows = [measure("(a) step (SX)", step, rng, args.calls),
            measure(f"(b) rollout, `mapaccum` over the step (MX), N = {args.horizon}", rollout, rng, args.calls),
            measure(f"(c) rollout, fully expanded (SX), N = {args.horizon}", rollout_sx, rng, args.calls)]
    section = markdown(rows, measure_graph_over_compiled_step(step, args.horizon, rng, args.calls),
                       args.horizon, args.calls, args.dt, load)
    if args.docs:
        write_section(ROOT / "docs" / "performance.md", section)
    print(section)
    return section


if __name__ == "__main__":
    main()
