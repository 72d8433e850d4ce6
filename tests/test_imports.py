"""The package's import graph has no cycle, and the core never imports the experiments wing. Every module is
read with ``ast``: imports at module level and inside functions (lazy ones) alike, absolute and relative
(``from . import x``), so a cycle hidden behind a function-level import still fails here, named module by
module. Imports under ``if TYPE_CHECKING:`` are for type checkers and never run; they are left out."""

from __future__ import annotations

import ast

from conftest import import_from_base, package_sources


def runtime_nodes(tree: ast.AST) -> list[ast.AST]:
    """Every node of ``tree`` except the bodies of ``if TYPE_CHECKING:`` blocks (imports for type checkers
    only, which never run)."""
    nodes, pending = [], [tree]
    while pending:
        node = pending.pop()
        nodes.append(node)
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            pending += [node.test, *node.orelse]
            continue
        pending += ast.iter_child_nodes(node)
    return nodes


def import_targets(source: str, module: str, is_package: bool, modules: set[str]) -> set[str]:
    """The modules of ``modules`` that ``module`` imports anywhere in its source: ``import a.b`` names
    ``a.b``; ``from a import b`` names ``a.b`` when that is a module, else ``a``; relative forms resolve
    against ``module``'s package. A name outside ``modules`` falls back to its longest known prefix."""
    found: set[str] = set()

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    for node in runtime_nodes(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = import_from_base(node, module, is_package)
            full = [f"{base}.{alias.name}" if base else alias.name for alias in node.names]
            names = [name if name in modules else base for name in full]
        else:
            continue
        found.update(target for target in map(known, names) if target is not None)
    found.discard(module)
    return found


def import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    modules = set(sources)
    return {module: import_targets(text, module, is_package, modules)
            for module, (text, is_package) in sources.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan), each written as a path
    ``a -> b -> ... -> a`` along import edges, starting at the component's first module in sorted order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:  # the package's graph is shallow: recursion depth stays small
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return [shortest_cycle(graph, set(component), component[0]) for component in sorted(components)]


def shortest_cycle(graph: dict[str, set[str]], members: set[str], start: str) -> list[str]:
    """The shortest import path from ``start`` back to itself inside ``members`` (breadth first)."""
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for target in sorted(graph[node] & members):
                if target == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [*reversed(path), start]
                if target not in parents:
                    parents[target] = node
                    following.append(target)
        frontier = following
    raise AssertionError(f"{start} is in no cycle")


def test_the_package_has_no_import_cycle() -> None:
    sources = package_sources()
    assert {"marl_vlcm.data", "marl_vlcm.critics.vlcm.model", "marl_vlcm.jobs.train"} <= set(sources)
    found = cycles(import_graph(sources))
    assert found == [], "import cycles: " + "; ".join(" -> ".join(cycle) for cycle in found)


def test_cycle_check_finds_lazy_and_relative_cycles() -> None:
    """The checker itself: a cycle through a function-level import, one through ``from . import x``, and
    an acyclic chain that must pass."""
    sources = {
        "p": ("", True),
        "p.a": ("def load():\n    from p.b import thing\n", False),
        "p.b": ("import p.c\n", False),
        "p.c": ("from . import a\n", False),
        "p.d": ("from p import e\n", False),
        "p.e": ("from .f import g\n", False),
        "p.f": ("import json\n", False),
        "q": ("from q import sub\n", True),
        "q.sub": ("import q\n", False),
        "t": ("from t import hints\n", True),
        "t.hints": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from t import Thing\n", False),
    }
    graph = import_graph(sources)
    assert graph["p.c"] == {"p.a"} and graph["p.d"] == {"p.e"} and graph["p.e"] == {"p.f"} and graph["t.hints"] == set()
    assert cycles(graph) == [["p.a", "p.b", "p.c", "p.a"], ["q", "q.sub", "q"]]


WING = "marl_vlcm.experiments"


def core_imports_of_the_wing(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """``importer -> imported`` for every core module (one outside :data:`WING`) that imports the experiments
    wing anywhere in its source (a lazy import counts; ``if TYPE_CHECKING:`` blocks do not)."""
    bad = []
    for module, targets in sorted(import_graph(sources).items()):
        if module == WING or module.startswith(WING + "."):
            continue
        bad += [f"{module} -> {t}" for t in sorted(targets) if t == WING or t.startswith(WING + ".")]
    return bad


def test_the_core_never_imports_the_experiments_wing() -> None:
    """The wing (grids, their statistics and reports) sits above the core: no module of ``marl_vlcm`` outside
    ``marl_vlcm/experiments/`` imports it, so no run of a core job depends on its code (the CLI reaches the
    wing's jobs through the module names of ``cli.JOBS`` alone)."""
    sources = package_sources()
    assert {WING, f"{WING}.grid", "marl_vlcm.jobs.evaluate_critic", "marl_vlcm.cli"} <= set(sources)
    found = core_imports_of_the_wing(sources)
    assert found == [], "core modules importing the experiments wing: " + "; ".join(found)


def test_wing_check_finds_lazy_relative_and_from_imports() -> None:
    """The checker itself: a function-level import, ``from marl_vlcm import experiments``, a relative import
    from a core package and an import under ``TYPE_CHECKING`` (left out); the wing importing the core passes."""
    sources = {
        "marl_vlcm": ("from . import experiments\n", True),
        "marl_vlcm.jobs": ("", True),
        "marl_vlcm.jobs.a": ("def f():\n    from marl_vlcm.experiments.grid import run_grid\n", False),
        "marl_vlcm.jobs.b": ("from marl_vlcm import experiments\n", False),
        "marl_vlcm.jobs.c": ("from ..experiments import stats\n", False),
        "marl_vlcm.jobs.d": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                             "    from marl_vlcm.experiments import grid\n", False),
        "marl_vlcm.metrics": ("import numpy\n", False),
        "marl_vlcm.experiments": ("", True),
        "marl_vlcm.experiments.grid": ("from marl_vlcm.metrics import spearman\nfrom . import stats\n", False),
        "marl_vlcm.experiments.stats": ("from marl_vlcm.jobs import a\n", False),
    }
    assert core_imports_of_the_wing(sources) == ["marl_vlcm -> marl_vlcm.experiments",
                                                 "marl_vlcm.jobs.a -> marl_vlcm.experiments.grid",
                                                 "marl_vlcm.jobs.b -> marl_vlcm.experiments",
                                                 "marl_vlcm.jobs.c -> marl_vlcm.experiments.stats"]
