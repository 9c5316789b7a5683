"""No import circles under hil/: the module graph, read with ast, has no cycle.

Every ``import`` and ``from ... import`` that names a hil module is an edge, wherever it stands (module
level, inside a function, under ``if TYPE_CHECKING``): a circle through a function-local import is still a
circle, it only waits for the function to be called. ``from hil.x import y`` is an edge to ``hil.x`` (its
package ``__init__``) and, when ``hil.x.y`` is a module, an edge to it too. A package ``__init__`` is its own
node (``hil.x``): its imports of submodules are edges out of it, and a submodule's ``from hil.x import ...``
is an edge into it. Importing ``hil.x.y`` also runs ``hil.x``'s ``__init__`` first, but Python starts that
before the submodule, so the implied child-to-parent step is no circle and is not counted.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hil"


def module_names() -> dict[str, Path]:
    """Every module under hil/, by dotted name (a package by its own name, for its __init__.py)."""
    names = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def _absolute(module: str | None, level: int, importer: str, is_package: bool) -> str | None:
    """The absolute name of a (possibly relative) ``from`` import's module."""
    if level == 0:
        return module
    base = importer.split(".")
    drop = level - 1 if is_package else level
    if drop >= len(base):
        return None
    base = base[: len(base) - drop]
    return ".".join([*base, module]) if module else ".".join(base)


def imports_of(name: str, path: Path, modules: set[str]) -> set[str]:
    """The hil modules that the module ``name`` imports, anywhere in its text."""
    is_package = path.name == "__init__.py"
    targets: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                targets.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node.module, node.level, name, is_package)
            if base is None:
                continue
            targets.add(base)
            for alias in node.names:
                targets.add(f"{base}.{alias.name}")  # kept only if it is a module
    return {t for t in targets if t in modules and t != name}


def import_graph() -> dict[str, set[str]]:
    names = module_names()
    return {name: imports_of(name, path, set(names)) for name, path in names.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def a_circle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One concrete circle inside a strongly connected component: a -> b -> ... -> a."""
    members = set(component)
    start = component[0]
    # breadth-first from start back to start, inside the component
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & members):
                if child == start:
                    return [*paths[node], start]
                if child not in paths:
                    paths[child] = [*paths[node], child]
                    nxt.append(child)
        frontier = nxt
    return [*component, start]  # not reached: a component is strongly connected


def test_the_walk_sees_the_package() -> None:
    graph = import_graph()
    assert "hil" in graph and "hil.cli" in graph and "hil.stack.launcher" in graph
    assert "hil.arm.kernels" in graph["hil.arm.model"]  # from hil.arm import kernels: the submodule
    assert "hil.arm" in graph["hil.arm.model"]  # ... and the package __init__ it runs
    assert "hil.stack.launcher" in graph["hil.cli"]  # a function-local import is an edge


def test_the_cycle_finder_finds_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"} - {"e"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert a_circle(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_relative_imports_resolve() -> None:
    assert _absolute("y", 1, "hil.x.z", is_package=False) == "hil.x.y"
    assert _absolute(None, 1, "hil.x", is_package=True) == "hil.x"
    assert _absolute("y", 2, "hil.x.z", is_package=False) == "hil.y"


def test_no_import_circles_under_hil() -> None:
    graph = import_graph()
    circles = [f"{', '.join(c)} (e.g. {' -> '.join(a_circle(graph, c))})" for c in cycles(graph)]
    assert not circles, "import circles under hil/:\n  " + "\n  ".join(circles)
