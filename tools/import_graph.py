"""The tree's module import graph, read statically: its cycles and its layer rule.

Every ``import`` and ``from ... import`` of a module counts, wherever it stands: at the top,
inside a function (a lazy import still needs the other module, and still means the two know
each other), and under ``if TYPE_CHECKING:`` (a type-only arrow is still an arrow for a reader,
and a circle through it is still a circle). ``from pkg import name`` is an arrow to the
submodule ``pkg.name`` when there is one, else to ``pkg``. Only the tree's own modules are
nodes; imports of the standard library and of dependencies are left out. The implicit import
of a parent package's ``__init__`` is not an arrow. Imports made by name at run time
(``importlib.import_module``) are invisible here: ``firmware_sim.engines`` loads the C engines
that way, as plugins.

The layer rule (docs/architecture.md §2) is :data:`ALLOWED`.

    python -m tools.import_graph          # cycles and layer violations, exit 1 if any
"""

from __future__ import annotations

import ast
import itertools
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "firmware_sim", "host", "workbench", "firmware", "tools")
"""The packages pyproject installs, and the developers' tools."""

ALLOWED: Mapping[str, frozenset[str]] = {
    "protocol": frozenset(),
    "firmware_sim": frozenset({"protocol"}),
    "firmware": frozenset({"protocol", "firmware_sim"}),
    "host": frozenset({"protocol"}),
    "workbench": frozenset({"protocol", "firmware_sim", "firmware", "host"}),
}
"""Which other packages a package may import (its own is always allowed), with no exception
for any module. ``firmware`` (the C port's Python side) wraps its tick as a drop-in for
``firmware_sim.controller``; ``host`` reaches a drive only through ``protocol``;
``workbench`` (the CLI and whatever runs the emulator or the tick in this process) sits on
them all. ``tools`` may import anything and is not listed."""


@dataclass(frozen=True)
class Arrow:
    """``source`` imports ``target`` at ``line``; ``type_only`` under ``if TYPE_CHECKING:``."""

    source: str
    target: str
    line: int
    type_only: bool = False

    def __str__(self) -> str:
        note = " (TYPE_CHECKING)" if self.type_only else ""
        return f"{self.source} -> {self.target} (line {self.line}){note}"


def discover(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> dict[str, Path]:
    """Every module of ``packages`` under ``root``: dotted name -> source file."""
    modules: dict[str, Path] = {}
    for package in packages:
        base = root / package
        for path in sorted(base.rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if any(part.startswith(".") or part == "__pycache__" for part in parts):
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _known(name: str, modules: Mapping[str, Path]) -> str | None:
    """The deepest of ``name`` and its parents that is one of ours."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


class _Collector(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, modules: Mapping[str, Path]) -> None:
        self.module = module
        self.package = module if is_package else module.rpartition(".")[0]
        self.modules = modules
        self.arrows: list[Arrow] = []
        self.type_only = False

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            outer, self.type_only = self.type_only, True
            for child in node.body:
                self.visit(child)
            self.type_only = outer
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def _add(self, target: str | None, line: int) -> None:
        if target is not None and target != self.module:
            self.arrows.append(Arrow(self.module, target, line, self.type_only))

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(_known(alias.name, self.modules), node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base_parts = self.package.split(".")
            if node.level > 1:
                base_parts = base_parts[:-(node.level - 1)]
            base = ".".join([*base_parts, node.module] if node.module else base_parts)
        else:
            base = node.module or ""
        for alias in node.names:
            submodule = f"{base}.{alias.name}"
            target = submodule if alias.name != "*" and submodule in self.modules else base
            self._add(_known(target, self.modules), node.lineno)


def arrows_of(module: str, path: Path, modules: Mapping[str, Path]) -> list[Arrow]:
    """The arrows from ``module`` (source in ``path``) to the other modules of ``modules``."""
    collector = _Collector(module, path.name == "__init__.py", modules)
    collector.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
    return collector.arrows


def import_graph(modules: Mapping[str, Path]) -> dict[str, list[Arrow]]:
    """module -> its arrows (one per import statement and target)."""
    return {module: arrows_of(module, path, modules) for module, path in modules.items()}


def _strongly_connected(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """Tarjan's components, iteratively (no recursion limit on a deep tree)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            for successor in successors:
                if successor not in index:
                    index[successor] = low[successor] = counter
                    counter += 1
                    stack.append(successor)
                    on_stack.add(successor)
                    work.append((successor, iter(sorted(graph[successor]))))
                    break
                if successor in on_stack:
                    low[node] = min(low[node], index[successor])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(sorted(component))
    return components


def _shortest_cycle(start: str, members: set[str], graph: Mapping[str, Iterable[str]]) -> list[str]:
    """A shortest path start -> ... -> start inside one component (breadth first)."""
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for successor in sorted(graph[node]):
                if successor not in members:
                    continue
                if successor == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [*reversed(path), start]
                if successor not in previous:
                    previous[successor] = node
                    following.append(successor)
        frontier = following
    raise AssertionError(f"{start} is in a component but on no cycle")  # pragma: no cover


def find_cycles(graph: Mapping[str, Iterable[Arrow]]) -> list[list[Arrow]]:
    """One shortest cycle per strongly connected component of more than one module: the
    arrows a -> b -> ... -> a, each with its line. Empty when the graph has no circle."""
    targets = {module: {arrow.target for arrow in arrows} for module, arrows in graph.items()}
    cycles = []
    for component in _strongly_connected(targets):
        if len(component) < 2:
            continue
        path = _shortest_cycle(component[0], set(component), targets)
        cycles.append([next(a for a in graph[source] if a.target == target)
                       for source, target in itertools.pairwise(path)])
    return cycles


def format_cycle(cycle: list[Arrow]) -> str:
    """``a -> b -> a`` and, below, where each arrow is written."""
    names = " -> ".join([cycle[0].source, *(arrow.target for arrow in cycle)])
    return names + "".join(f"\n    {arrow}" for arrow in cycle)


def _allowed(module: str, rules: Mapping[str, frozenset[str]]) -> frozenset[str] | None:
    package = module.split(".")[0]
    if package not in rules:
        return None  # no rule: may import anything
    return rules[package] | {package}


def layer_violations(graph: Mapping[str, Iterable[Arrow]],
                     rules: Mapping[str, frozenset[str]] = ALLOWED) -> list[Arrow]:
    """The arrows that go to a package their module's layer may not import."""
    bad = []
    for module, arrows in sorted(graph.items()):
        allowed = _allowed(module, rules)
        if allowed is None:
            continue
        bad.extend(a for a in arrows if a.target.split(".")[0] not in allowed)
    return bad


def main() -> int:
    graph = import_graph(discover())
    cycles = find_cycles(graph)
    violations = layer_violations(graph)
    for cycle in cycles:
        print("cycle:", format_cycle(cycle))
    for arrow in violations:
        print("layer:", arrow)
    if not cycles and not violations:
        arrows = sum(len(a) for a in graph.values())
        print(f"{len(graph)} modules, {arrows} imports of ours: no cycle, layers kept")
    return 1 if cycles or violations else 0


if __name__ == "__main__":
    sys.exit(main())
