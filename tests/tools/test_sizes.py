"""The house's size rule (docs/architecture.md §2): no module of the product's packages over
500 lines, no function over 60, but the hand-inlined fast tick, which lives in a module whose
name says so."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("protocol", "firmware_sim", "host", "workbench")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60
INLINED_BY_DESIGN = {("firmware_sim/tick_fast.py", "tick")}
"""(module, function) written out inline for speed, pinned bit-exact to the reference tick by
the vectors."""


def _modules() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _long_functions(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [(node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(tree)
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            and node.end_lineno is not None
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]


def test_no_module_over_500_lines_and_no_function_over_60() -> None:
    modules = _modules()
    assert len(modules) > 100  # the packages are where the rule looks
    over = []
    for path in modules:
        name = path.relative_to(ROOT).as_posix()
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > MAX_MODULE_LINES:
            over.append(f"{name}: {lines} lines")
        over += [f"{name}: {function}() {n} lines" for function, n in _long_functions(path)
                 if (name, function) not in INLINED_BY_DESIGN]
    assert not over, "\n".join(over)


def test_the_one_exception_is_still_inlined() -> None:
    """The exception is named by module and function: it goes when the fast tick does."""
    for module, function in INLINED_BY_DESIGN:
        assert function in dict(_long_functions(ROOT / module)), (module, function)
