"""Compiled CasADi functions (codegen), compiled NLP solvers (nlp_codegen) and the buffered caller (fastcall).

The vessel step and rollout, and the paper filter's two nominal NLPs (the one test that compiles
them, 20 to 40 s on a clean machine), use the default on-disk cache, so only the first run of the
suite compiles them; tests that need an empty cache use tiny functions in a temporary directory.
"""

from __future__ import annotations

import logging
import platform
import stat
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from asv_safety.control.codegen import (
    DEFAULT_FLAGS,
    FunctionMemo,
    build_key,
    cache_directory,
    compile_enabled,
    compiled,
    find_compiler,
    generate_source,
)
from asv_safety.control.fastcall import FastFunction
from asv_safety.control.nlp import nlp_options
from asv_safety.control.nlp_codegen import compiled_nlpsol
from asv_safety.control.nonlinear_rollouts import OpenLoop
from asv_safety.errors import ConfigError, DimensionError
from asv_safety.model import CyberShipII

CC = find_compiler()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on PATH")
# Bit-for-bit agreement needs the VM and the generated code to round alike; stated for x86-64 Linux.
BITWISE = sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")
ROOT = Path(__file__).resolve().parents[1]
DT, N = 0.2, 30


@pytest.fixture(scope="module")
def model():
    return CyberShipII()


@pytest.fixture(scope="module")
def step(model):
    return model.discrete_jacobians(DT)


@pytest.fixture(scope="module")
def rollout(step):
    return step.mapaccum("rollout", N)


def draws(rng, count, horizon=None):
    tail = () if horizon is None else (horizon,)
    for _ in range(count):
        x = np.array([1.0, -2.0, 0.3, 0.5, 0.05, 0.1]) + 0.2 * rng.standard_normal(6)
        yield x, 3.0 * rng.standard_normal((3, *tail)), 0.5 * rng.standard_normal((2, *tail))


def assert_agree(ours, reference):
    for a, b in zip(ours, reference, strict=True):
        if BITWISE:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def tiny(name, constant=1.0):
    x = ca.SX.sym("x", 2)
    return ca.Function(name, [x], [ca.sin(x) * x + constant, ca.sum1(x * x)], ["x"], ["y", "s"])


def counting_compiler(tmp_path: Path, *, sleep: float = 0.0, broken: bool = False) -> tuple[str, Path]:
    """A compiler command that logs each run to a file, then runs the real compiler (or fails)."""
    log = tmp_path / "compiler_runs.log"
    script = tmp_path / ("broken_cc" if broken else "counting_cc")
    body = [f'echo run >> "{log}"', f"sleep {sleep}"]
    if broken:  # write a half library where it was told to, then fail: it must never be loaded
        body += ['while [ "$#" -gt 0 ]; do if [ "$1" = "-o" ]; then echo garbage > "$2"; fi; shift; done', "exit 1"]
    else:
        body.append(f'exec "{CC[0]}" "$@"')
    script.write_text("#!/bin/sh\n" + "\n".join(body) + "\n")
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return str(script), log


def runs(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


# -- compiled equals interpreted ---------------------------------------------------------------------------

@needs_cc
def test_compiled_step_equals_the_interpreted_step(step):
    fast = compiled(step, enabled=True)
    assert fast.class_name() == "External"
    assert fast.name_in() == step.name_in() and fast.name_out() == step.name_out()
    f_interp, f_comp = FastFunction(step), FastFunction(fast)
    for x, F, w in draws(np.random.default_rng(1), 200):
        assert_agree(f_comp(x, F, w), f_interp(x, F, w))


@needs_cc
def test_compiled_rollout_equals_the_interpreted_rollout_and_a_numpy_loop(model, step, rollout):
    fast = compiled(rollout, enabled=True)
    assert fast.class_name() == "External"
    f_interp, f_comp, f_step = FastFunction(rollout), FastFunction(fast), FastFunction(step)
    for x0, F, w in draws(np.random.default_rng(2), 5, horizon=N):
        out = f_comp(x0, F, w)
        assert_agree(out, f_interp(x0, F, w))
        X, A, B, E = out
        x = x0
        for k in range(N):  # an independent reference: the NumPy model, one step at a time
            _, A_k, B_k, E_k = f_step(x, F[:, k], w[:, k])
            x = model.step(x, F[:, k], w[:, k], DT)
            np.testing.assert_allclose(X[:, k], x, rtol=0, atol=1e-10)
            np.testing.assert_allclose(A[:, 6 * k:6 * k + 6], A_k, rtol=0, atol=1e-10)
            np.testing.assert_allclose(B[:, 3 * k:3 * k + 3], B_k, rtol=0, atol=1e-10)
            np.testing.assert_allclose(E[:, 2 * k:2 * k + 2], E_k, rtol=0, atol=1e-10)


def test_the_controllers_open_loop_steps_equal_the_numpy_model(model):
    """The compiled step the controllers roll their plans with is the model's own step, to rounding."""
    loop = OpenLoop(model, DT)
    for x, F, w in draws(np.random.default_rng(3), 50, horizon=5):
        V = F.T
        xk = x
        for v in V:
            xk = model.step(xk, v, w[:, 0], DT)
        np.testing.assert_allclose(loop.step(x, V[0], w[:, 0]), model.step(x, V[0], w[:, 0], DT), rtol=0, atol=1e-12)
        np.testing.assert_allclose(loop.final(x, V, w[:, 0]), xk, rtol=0, atol=1e-11)


def test_the_source_and_its_key_depend_on_the_structure_only(model):
    a, b = model.discrete_jacobians(DT), CyberShipII().discrete_jacobians(DT)
    assert generate_source(a) == generate_source(b)
    key = build_key(generate_source(a), ("cc",), DEFAULT_FLAGS)
    assert key == build_key(generate_source(b), ("cc",), DEFAULT_FLAGS)
    assert key != build_key(generate_source(model.discrete_jacobians(0.1)), ("cc",), DEFAULT_FLAGS)
    assert key != build_key(generate_source(a), ("cc",), ("-O1", "-fPIC", "-shared"))


# -- the cache ---------------------------------------------------------------------------------------------

@needs_cc
def test_a_second_build_compiles_nothing(tmp_path):
    cc, log = counting_compiler(tmp_path)
    memo, cache = FunctionMemo(), tmp_path / "cache"
    first = compiled(tiny("tiny_cache"), compiler=cc, cache_dir=cache, memo=memo, enabled=True)
    assert first.class_name() == "External" and runs(log) == 1 and memo.compiler_runs == 1
    # the same structure, built again: the memo answers, nothing is compiled or loaded
    assert compiled(tiny("tiny_cache"), compiler=cc, cache_dir=cache, memo=memo, enabled=True) is first
    # a new process (a fresh memo) finds the library on disk
    other = FunctionMemo()
    again = compiled(tiny("tiny_cache"), compiler=cc, cache_dir=cache, memo=other, enabled=True)
    assert again.class_name() == "External" and runs(log) == 1 and other.compiler_runs == 0
    np.testing.assert_array_equal(FastFunction(again)([0.3, -1.0])[0], FastFunction(first)([0.3, -1.0])[0])
    # another structure is another library
    compiled(tiny("tiny_cache", constant=2.0), compiler=cc, cache_dir=cache, memo=memo, enabled=True)
    assert runs(log) == 2 and len(list(cache.glob("*.so"))) == 2
    assert not list(cache.glob("*.build")), "temporary build directories are removed"


# The racing processes load codegen alone (stub packages), not the whole library: a faster start.
RACER = f"""
import sys, types
for name, path in (("asv_safety", {str(ROOT / "src" / "asv_safety")!r}),
                   ("asv_safety.control", {str(ROOT / "src" / "asv_safety" / "control")!r})):
    sys.modules[name] = types.ModuleType(name)
    sys.modules[name].__path__ = [path]
import casadi as ca
from asv_safety.control.codegen import compiled
x = ca.SX.sym("x", 2)
f = ca.Function("tiny_race", [x], [ca.sin(x) * x])
g = compiled(f, compiler=sys.argv[1], cache_dir=sys.argv[2], enabled=True)
print(g.class_name(), float(g([0.5, 1.0])[1]))
"""


@needs_cc
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="POSIX locks and shell compiler wrapper")
def test_two_processes_building_the_same_function_both_load_one_valid_library(tmp_path):
    cc, log = counting_compiler(tmp_path, sleep=1.0)  # slow enough for the two builds to overlap
    cache = tmp_path / "cache"
    procs = [subprocess.Popen([sys.executable, "-c", RACER, cc, str(cache)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err for _, err in outs]
    expected = f"External {np.sin(1.0) * 1.0}"
    assert [out.strip() for out, _ in outs] == [expected, expected]
    assert runs(log) == 1, "the second process waits for the first one's library"
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob("*.build"))


def test_where_the_cache_and_the_compiler_are_found(tmp_path, monkeypatch):
    monkeypatch.setenv("ASV_SAFETY_CACHE", str(tmp_path / "root"))
    assert cache_directory() == tmp_path / "root" / "compiled"
    monkeypatch.delenv("ASV_SAFETY_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_directory() == tmp_path / "xdg" / "asv_safety" / "compiled"
    monkeypatch.setenv("CC", "no-such-compiler-here --flag")
    assert find_compiler() is None
    if CC is not None:
        monkeypatch.setenv("CC", f"{CC[0]} -m64")
        assert find_compiler() == (CC[0], "-m64")
    with pytest.raises(ConfigError, match="compiled\\(\\) needs a casadi.Function, got ndarray"):
        compiled(np.eye(2), enabled=True)


# -- fallbacks ---------------------------------------------------------------------------------------------

def test_disabled_compilation_returns_the_function_itself(tmp_path, monkeypatch, caplog):
    f = tiny("tiny_off")
    cc, log = counting_compiler(tmp_path) if CC is not None else ("cc", tmp_path / "none.log")
    monkeypatch.setenv("ASV_SAFETY_COMPILE", "0")
    assert not compile_enabled()
    with caplog.at_level(logging.DEBUG, logger="asv_safety"):
        assert compiled(f, compiler=cc, cache_dir=tmp_path / "cache") is f
        assert compiled(f, compiler=cc, cache_dir=tmp_path / "cache", enabled=False) is f
    assert runs(log) == 0 and not (tmp_path / "cache").exists()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    monkeypatch.setenv("ASV_SAFETY_COMPILE", "maybe")
    with pytest.raises(ConfigError, match="ASV_SAFETY_COMPILE must be 0 or 1"):
        compiled(f)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="shell compiler wrapper")
def test_a_broken_compiler_falls_back_with_a_warning_and_leaves_no_library(tmp_path, caplog):
    f, cache = tiny("tiny_broken"), tmp_path / "cache"
    cc, log = counting_compiler(tmp_path, broken=True)
    with caplog.at_level(logging.WARNING, logger="asv_safety"):
        assert compiled(f, compiler=cc, cache_dir=cache, memo=FunctionMemo(), enabled=True) is f
        assert compiled(f, compiler=str(tmp_path / "no-such-cc"), cache_dir=cache, enabled=True) is f
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(messages) == 2 and all("tiny_broken failed, using the interpreted function" in m for m in messages)
    assert "exited with 1" in messages[0]
    assert runs(log) == 1 and not list(cache.glob("*.so")) and not list(cache.glob("*.build"))


@needs_cc
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="-z defs is passed on Linux")
def test_a_graph_over_a_compiled_function_stays_interpreted(tmp_path, caplog):
    inner = compiled(tiny("tiny_inner"), cache_dir=tmp_path, memo=FunctionMemo(), enabled=True)
    graph = inner.map(3, "serial")
    with caplog.at_level(logging.WARNING, logger="asv_safety"):
        assert compiled(graph, cache_dir=tmp_path, memo=FunctionMemo(), enabled=True) is graph
    assert any("undefined reference" in r.getMessage() for r in caplog.records)
    np.testing.assert_allclose(FastFunction(graph)(np.ones((2, 3)))[1], np.full((1, 3), 2.0))


@needs_cc
def test_an_unusable_cached_library_is_rebuilt(tmp_path, caplog):
    f, cache = tiny("tiny_corrupt"), tmp_path / "cache"
    cc, log = counting_compiler(tmp_path)
    key = build_key(generate_source(f), (cc,), DEFAULT_FLAGS)
    cache.mkdir()
    (cache / f"tiny_corrupt-{key[:32]}.so").write_text("not a library")
    with caplog.at_level(logging.WARNING, logger="asv_safety"):
        g = compiled(f, compiler=cc, cache_dir=cache, memo=FunctionMemo(), enabled=True)
    assert g.class_name() == "External" and runs(log) == 1
    assert any("is unusable" in r.getMessage() for r in caplog.records)


# -- FastFunction ------------------------------------------------------------------------------------------

def fast_variants(step):
    yield step
    if CC is not None:
        yield compiled(step, enabled=True)


def test_fast_function_equals_a_plain_call_with_sparse_outputs_densified(step):
    assert not step.sparsity_out(1).is_dense(), "A has structural zeros: the densifying path is exercised"
    for fn in fast_variants(step):
        fast = FastFunction(fn)
        assert fast.shapes_in == ((6,), (3,), (2,)) and fast.shapes_out == ((6,), (6, 6), (6, 3), (6, 2))
        for x, F, w in draws(np.random.default_rng(3), 20):
            plain = [np.array(out) for out in fn(x, F, w)]
            for ours, ref in zip(fast(x, F, w), plain, strict=True):
                np.testing.assert_array_equal(ours, ref.reshape(ours.shape))


def test_fast_function_copy_choice(step):
    x, F, w = next(draws(np.random.default_rng(4), 1))
    reused, fresh = FastFunction(step, copy=False), FastFunction(step)
    a, b = reused(x, F, w), reused(x + 0.1, F, w)
    assert all(p is q for p, q in zip(a, b, strict=True)), "copy=False hands back the same arrays"
    np.testing.assert_array_equal(a[0], fresh(x + 0.1, F, w)[0])
    c, d = fresh(x, F, w), fresh(x + 0.1, F, w)
    assert not np.array_equal(c[0], d[0]) and c[0] is not d[0]


def test_fast_function_inputs_shapes_and_sparse_inputs():
    D = ca.SX.sym("D", ca.Sparsity.diag(3))
    s, v = ca.SX.sym("s"), ca.SX.sym("v", 2)
    f = FastFunction(ca.Function("g", [D, s, v], [ca.mtimes(D, ca.DM.ones(3, 1)) * s, ca.vertcat(v, s).T]))
    diag, row = f(np.diag([1.0, 2.0, 3.0]) + np.triu(np.ones((3, 3)), 1), 2.0, [[1.0], [4.0]])
    np.testing.assert_array_equal(diag, [2.0, 4.0, 6.0])  # only the pattern's entries are read
    np.testing.assert_array_equal(row, [[1.0, 4.0, 2.0]])
    with pytest.raises(DimensionError, match=r"input i2 must have shape \(2,\), got \(3,\)"):
        f(np.eye(3), 1.0, [1.0, 2.0, 3.0])
    with pytest.raises(DimensionError, match="g takes 3 inputs, got 2"):
        f(np.eye(3), 1.0)


# -- compiled NLP solvers ------------------------------------------------------------------------------------

def tiny_nlp(weight=1.0):
    """A small parametric NLP with an active nonlinear constraint (Rosenbrock inside a disk)."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 2)
    f = weight * (1.0 - x[0] + p[0]) ** 2 + 100.0 * (x[1] - x[0] ** 2) ** 2
    return {"x": x, "p": p, "f": f, "g": ca.sumsqr(x) - p[1]}


def solutions(solver, params):
    return [np.concatenate([np.asarray(v).ravel() for v in solver(x0=[0.1, 0.1], p=q, lbg=-np.inf, ubg=0.0).values()])
            for q in params]


@needs_cc
def test_a_compiled_nlp_solver_answers_as_the_interpreted_one_and_builds_once(tmp_path, caplog):
    cc, log = counting_compiler(tmp_path)
    cache, opts = tmp_path / "cache", nlp_options("sqpmethod")
    params = [[0.0, 0.5], [0.3, 2.0], [-0.2, 0.8]]
    reference = solutions(ca.nlpsol("tiny", "sqpmethod", tiny_nlp(), opts), params)
    first = compiled_nlpsol("tiny", "sqpmethod", tiny_nlp(), opts, compiler=cc, cache_dir=cache,
                            memo=FunctionMemo(), enabled=True)
    assert runs(log) == 1 and len(list(cache.glob("nlp_tiny-*.so"))) == 1
    assert_agree(solutions(first, params), reference)
    # a new process finds the library: no compiler run, no C generated, the same answers
    again = compiled_nlpsol("tiny", "sqpmethod", tiny_nlp(), opts, compiler=cc, cache_dir=cache,
                            memo=FunctionMemo(), enabled=True)
    assert runs(log) == 1
    assert_agree(solutions(again, params), reference)
    # another NLP (a constant changed) is another library
    compiled_nlpsol("tiny", "sqpmethod", tiny_nlp(2.0), opts, compiler=cc, cache_dir=cache, enabled=True)
    assert runs(log) == 2 and len(list(cache.glob("nlp_tiny-*.so"))) == 2
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="shell compiler wrapper")
def test_a_broken_compiler_leaves_the_interpreted_nlp_solver(tmp_path, caplog):
    cc, log = counting_compiler(tmp_path, broken=True)
    opts, params = nlp_options("sqpmethod"), [[0.3, 2.0]]
    with caplog.at_level(logging.WARNING, logger="asv_safety"):
        solver = compiled_nlpsol("tiny_b", "sqpmethod", tiny_nlp(), opts, compiler=cc, cache_dir=tmp_path / "c",
                                 enabled=True)
    assert runs(log) == 1 and not list((tmp_path / "c").glob("*.so"))
    assert any("NLP tiny_b failed, using the interpreted solver" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(solutions(solver, params)[0],
                                  solutions(ca.nlpsol("tiny_b", "sqpmethod", tiny_nlp(), opts), params)[0])
    assert compiled_nlpsol("tiny_b", "sqpmethod", tiny_nlp(), opts, enabled=False).name() == "tiny_b"


@needs_cc
def test_the_filters_compiled_nominal_and_its_last_state_agree_with_the_interpreted_ones(monkeypatch, caplog):
    """The filter's nominal SQP on compiled functions gives the interpreted solver's plans, and the
    prediction's last state alone (asked before each linearization) is that linearization's last state."""
    from asv_safety import load_scenario
    from asv_safety.control.backup import hold_tail
    from asv_safety.control.factory import make_controller

    paper = load_scenario(ROOT / "configs" / "paper.toml")
    monkeypatch.setenv("ASV_SAFETY_COMPILE_NLP", "1")
    with caplog.at_level(logging.INFO, logger="asv_safety"):
        fast = make_controller(paper, "filter")
    # the compiled path was taken: no build failed, and the solver's functions are the library's
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    for problem in (fast.nominal.problem.cruise, fast.nominal.problem.arrival):
        names = problem.solver.get_function()
        assert names and all(problem.solver.get_function(f).class_name() == "External" for f in names)
    monkeypatch.setenv("ASV_SAFETY_COMPILE", "0")
    slow = make_controller(paper, "filter")
    rng = np.random.default_rng(4)
    pred = fast.filter.prediction
    for _ in range(8):
        x = np.array([rng.uniform(1, 20), rng.uniform(1, 4), rng.uniform(-0.5, 0.5), rng.uniform(0, 0.4), 0.0, 0.0])
        w = rng.uniform(-1.4, 1.4, 2)
        a = fast.nominal.optimize(x, w, np.zeros(len(fast.nominal.barriers)))
        b = slow.nominal.optimize(x, w, np.zeros(len(slow.nominal.barriers)))
        assert a.status == b.status
        assert_agree([a.u, a.x], [b.u, b.x])
        V, tail = rng.uniform(-8, 8, (pred.N, 3)), hold_tail(x + [2.0, 0, 0, 0, 0, 0], pred.M, 0.0)
        W = np.tile(w, (pred.K, 1))
        assert_agree([pred.final(x, V, tail.p_star, W, tail, w_ff=w)], [pred(x, V, tail.p_star, W, tail, w_ff=w).X[-1]])


@needs_cc
def test_the_nlp_switch_leaves_the_interpreted_solver_without_running_the_compiler(tmp_path, monkeypatch):
    cc, log = counting_compiler(tmp_path)
    monkeypatch.setenv("ASV_SAFETY_COMPILE_NLP", "off")
    opts = nlp_options("sqpmethod")
    solver = compiled_nlpsol("tiny_s", "sqpmethod", tiny_nlp(), opts, compiler=cc, cache_dir=tmp_path / "c")
    assert runs(log) == 0 and not (tmp_path / "c").exists()
    np.testing.assert_array_equal(solutions(solver, [[0.3, 2.0]])[0],
                                  solutions(ca.nlpsol("tiny_s", "sqpmethod", tiny_nlp(), opts), [[0.3, 2.0]])[0])
    monkeypatch.setenv("ASV_SAFETY_COMPILE_NLP", "perhaps")
    with pytest.raises(ConfigError, match="ASV_SAFETY_COMPILE_NLP must be 0 or 1"):
        compiled_nlpsol("tiny_s", "sqpmethod", tiny_nlp(), opts, compiler=cc)
