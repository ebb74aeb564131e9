"""The import graph of src/: acyclic, one-way between the packages, no private names across modules.

Every module under ``src/`` is parsed with `ast`; every ``import x`` / ``from x import y`` (at
any depth: function-level imports count too) that names a module of the three packages is an
edge. ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``.
Importing ``a.b.c`` also runs ``a/__init__`` and ``a/b/__init__``; those implicit edges are left
out (every submodule would otherwise "cycle" through its package's ``__init__``).

Checked: (a) the graph is acyclic (the cycle is reported), (b) cql_agents and topo_nav_env never
import topo_nav, (c) topo_nav_env imports neither cql_agents nor topo_nav, (d) no ``from pkg.mod
import _private`` across modules, and (e) topo_nav imports its packages at module level only.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"
PACKAGES = ("topo_nav_env", "cql_agents", "topo_nav")

# Known violations, each to be removed (none left); the tests fail when a listed one is gone.
ALLOWED_CYCLE_EDGES: set[tuple[str, str]] = set()
ALLOWED_PRIVATE: set[tuple[str, str, str]] = set()


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((SRC / package).rglob("*.py")):
            parts = list(path.relative_to(SRC).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _resolve(name: str, module: str, level: int) -> str:
    """The absolute name of an import written in `module` (``level`` leading dots)."""
    if not level:
        return name
    is_package = MODULES[module].name == "__init__.py"
    base = module.split(".")[: len(module.split(".")) - level + is_package]
    return ".".join([*base, name] if name else base)


def _internal(name: str) -> str | None:
    """`name` or its longest prefix that is a module of the three packages."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in MODULES:
            return candidate
        parts.pop()
    return None


def _import_nodes(module: str) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of `module`, and whether it sits inside a function."""
    tree = ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))

    def walk(
        node: ast.AST, in_function: bool
    ) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, in_function
            inside = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            yield from walk(child, inside)

    yield from walk(tree, False)


def imports(module: str, functions_only: bool = False) -> Iterator[tuple[str, str | None]]:
    """(imported module, name taken from it or None) for every import of the three packages in
    `module`, at any depth (only those inside functions with `functions_only`)."""
    for node, in_function in _import_nodes(module):
        if functions_only and not in_function:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _internal(alias.name)
                if target:
                    yield target, None
            continue
        source = _resolve(node.module or "", module, node.level)
        for alias in node.names:
            submodule = f"{source}.{alias.name}"
            if submodule in MODULES:
                yield submodule, None
            elif _internal(source):
                yield _internal(source), alias.name


def graph() -> dict[str, set[str]]:
    return {
        module: {target for target, _ in imports(module) if target != module} for module in MODULES
    }


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `edges` as a closed path (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(edges.get(node, ())):
            if state.get(target) == 1:
                return [*path[path.index(target) :], target]
            if target not in state:
                cycle = visit(target)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def _package(module: str) -> str:
    return module.split(".")[0]


def test_every_package_is_found():
    assert {_package(m) for m in MODULES} == set(PACKAGES)
    assert "topo_nav.cli" in MODULES and "cql_agents.team" in MODULES


def test_the_import_graph_is_acyclic():
    edges = graph()
    assert {(a, b) for a, b in ALLOWED_CYCLE_EDGES if b in edges[a]} == ALLOWED_CYCLE_EDGES, (
        "an allowed edge is gone: drop it from ALLOWED_CYCLE_EDGES"
    )
    for a, b in ALLOWED_CYCLE_EDGES:
        edges[a].discard(b)
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_reports_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def _edges_into(sources: str, targets: set[str]) -> list[str]:
    return [
        f"{module} -> {target}"
        for module, imported in graph().items()
        if _package(module) == sources
        for target in sorted(imported)
        if _package(target) in targets
    ]


def test_the_learners_never_import_the_application():
    assert _edges_into("cql_agents", {"topo_nav"}) == []


def test_the_worlds_import_neither_the_learners_nor_the_application():
    assert _edges_into("topo_nav_env", {"cql_agents", "topo_nav"}) == []


def test_the_application_imports_its_own_modules_at_the_top():
    """Function-level imports in topo_nav are for optional dependencies (matplotlib, SB3, Ray,
    numba) only: one of the three packages imported inside a function would hide a cycle."""
    found = [
        f"{module} -> {target}"
        for module in MODULES
        if _package(module) == "topo_nav"
        for target, _ in imports(module, functions_only=True)
        # the [sb3] extra imports stable-baselines3 and torch, the [fast] extra numba
        if target not in ("cql_agents.sb3", "cql_agents.fast")
    ]
    assert found == []


def test_no_private_names_across_modules():
    found = {
        (module, source, name)
        for module in MODULES
        for source, name in imports(module)
        if name and name.startswith("_") and not name.startswith("__") and source != module
    }
    assert sorted(found - ALLOWED_PRIVATE) == []
    assert sorted(ALLOWED_PRIVATE - found) == [], "an allowed name is gone: drop it from the list"
