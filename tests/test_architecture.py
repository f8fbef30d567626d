"""The package's shape: import rules, no cycles, small modules and functions."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "asv_safety"
PACKAGE = "asv_safety"


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in SRC.rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(name: str) -> set[str]:
    """Package modules ``name`` imports at run time (``if TYPE_CHECKING:`` blocks excluded)."""
    path = MODULES[name]
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()

    def visit(nodes: list[ast.stmt] | list[ast.AST]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and _is_type_checking(node):
                visit(node.orelse)
                continue
            if isinstance(node, ast.Import):
                out.update(a.name for a in node.names if a.name.startswith(PACKAGE))
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith(PACKAGE):
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    out.add(sub if sub in MODULES else target)
            visit(list(ast.iter_child_nodes(node)))

    visit(tree.body)
    out.discard(name)
    return out


GRAPH = {name: _imports(name) for name in MODULES}


def _reaches(start: str, forbidden: set[str]) -> list[str]:
    """Package modules in ``forbidden`` that ``start`` imports directly."""
    return sorted(m for m in GRAPH[start] if any(m == f or m.startswith(f + ".") for f in forbidden))


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith(f"{PACKAGE}.control")))
def test_control_never_imports_the_outer_tools_or_the_parser(module):
    forbidden = {f"{PACKAGE}.{m}" for m in ("simulation", "plotting", "io", "cli", "campaign", "scenario", "compare",
                                            "bench")}
    assert not _reaches(module, forbidden)


def test_estimation_never_imports_planning_simulation_or_control():
    forbidden = {f"{PACKAGE}.{m}" for m in ("planning", "simulation", "control")}
    assert not _reaches(f"{PACKAGE}.estimation", forbidden)


def test_no_module_imports_its_own_package_init():
    offenders = []
    for name, path in MODULES.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        parents = {".".join(package.split(".")[:i]) for i in range(1, package.count(".") + 2)}
        if path.name != "__init__.py" and GRAPH[name] & parents:
            offenders.append((name, sorted(GRAPH[name] & parents)))
    assert not offenders, offenders


def test_no_import_cycles():
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def dfs(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(GRAPH.get(node, ())):
            if nxt not in GRAPH or nxt.endswith("__init__"):
                continue
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                dfs(nxt, stack + [nxt])
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state and "." in name:
            dfs(name, [name])
    # a package __init__ that re-exports its modules is not a cycle of concepts: skip edges into __init__s
    cycles = [c for c in cycles if not any(MODULES[m].name == "__init__.py" for m in c if m in MODULES)]
    assert not cycles, cycles


def test_importing_control_does_not_load_the_parser_or_the_loop():
    # asv_safety/__init__ imports everything for the public API: load asv_safety.control without it
    code = "\n".join([
        "import sys, types",
        "pkg = types.ModuleType('asv_safety')",
        f"pkg.__path__ = [{str(SRC)!r}]",
        "sys.modules['asv_safety'] = pkg",
        "import asv_safety.control",
        "print(','.join(m for m in ('asv_safety.scenario', 'asv_safety.simulation', 'asv_safety.plotting',"
        " 'asv_safety.io', 'asv_safety.cli', 'asv_safety.campaign') if m in sys.modules))",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60


@pytest.mark.parametrize("module", sorted(MODULES))
def test_modules_and_functions_are_small(module):
    path = MODULES[module]
    lines = path.read_text().splitlines()
    assert len(lines) <= MAX_MODULE_LINES, f"{path.name}: {len(lines)} lines"
    long = [f"{node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for node in ast.walk(ast.parse("\n".join(lines)))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, long
