"""The package's import graph has no cycle. Every module is read with ``ast``: imports at module level and
inside functions (lazy ones) alike, absolute and relative (``from . import x``), so a cycle hidden behind a
function-level import still fails here, named module by module. Imports under ``if TYPE_CHECKING:`` are for
type checkers and never run; they are left out."""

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
