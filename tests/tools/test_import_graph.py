"""No import circle in the tree, and the layer rule of docs/architecture.md §2 (the graph is
read statically by tools/import_graph.py: function-level and TYPE_CHECKING imports count)."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from tools.import_graph import (
    ALLOWED,
    PACKAGES,
    ROOT,
    Arrow,
    discover,
    find_cycles,
    format_cycle,
    import_graph,
    layer_violations,
    main,
)


@pytest.fixture(scope="module")
def tree() -> dict[str, list[Arrow]]:
    return import_graph(discover())


def _write(root: Path, files: dict[str, str]) -> dict[str, list[Arrow]]:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    packages = sorted({name.split("/")[0] for name in files})
    return import_graph(discover(root, packages))


# -- the tree ---------------------------------------------------------------------------------
def test_the_tree_has_no_import_cycle(tree: dict[str, list[Arrow]]) -> None:
    cycles = find_cycles(tree)
    assert not cycles, "import cycles:\n" + "\n".join(format_cycle(c) for c in cycles)


def test_the_tree_keeps_its_layers(tree: dict[str, list[Arrow]]) -> None:
    violations = layer_violations(tree)
    assert not violations, "imports across the layer rule:\n" + "\n".join(map(str, violations))


def test_host_imports_only_protocol(tree: dict[str, list[Arrow]]) -> None:
    """The drive-facing library reaches a drive only through the protocol: no module of
    ``host`` imports the emulator, the C port or the workbench, not even lazily."""
    reached = {a.target.split(".")[0] for m, arrows in tree.items() if m.split(".")[0] == "host"
               for a in arrows}
    assert reached <= {"host", "protocol"}, sorted(reached - {"host", "protocol"})


def test_every_module_of_every_package_is_read(tree: dict[str, list[Arrow]]) -> None:
    files = [p for package in PACKAGES for p in (ROOT / package).rglob("*.py")
             if "__pycache__" not in p.parts]
    assert len(tree) == len(files)
    assert {"protocol.frames", "firmware_sim.drive.node", "firmware_sim.drive.services",
            "host.client", "firmware.host", "tools.import_graph"} <= set(tree)
    assert any(m == "workbench.cli" or m.startswith("workbench.cli.") for m in tree)
    # the drive's known arrows are seen, a lazy one included
    node = {a.target for a in tree["firmware_sim.drive.node"]}
    assert {"firmware_sim.drive.services", "firmware_sim.drive.boot", "protocol.frames"} <= node
    services = {a.target for a in tree["firmware_sim.drive.services"]}
    assert "firmware_sim.flash" in services  # imported inside a method


def test_main_reports_a_clean_tree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main() == 0
    assert "no cycle, layers kept" in capsys.readouterr().out


# -- the cycle finder on injected packages ----------------------------------------------------
def test_an_injected_three_module_cycle_is_found_and_printed(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg import b\n",
        "pkg/b.py": "def later():\n    from pkg.c import thing\n    return thing\n",
        "pkg/c.py": ("from typing import TYPE_CHECKING\n"
                     "if TYPE_CHECKING:\n    from pkg.a import Something\nthing = 1\n"),
        "pkg/d.py": "import pkg.a\n",  # leads into the circle, is not on it
    })
    cycles = find_cycles(graph)
    assert len(cycles) == 1
    text = format_cycle(cycles[0])
    assert text.splitlines()[0] == "pkg.a -> pkg.b -> pkg.c -> pkg.a"
    assert "pkg.b -> pkg.c (line 2)" in text
    assert "pkg.c -> pkg.a (line 3) (TYPE_CHECKING)" in text


def test_two_circles_are_both_reported(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "import pkg.b\n", "pkg/b.py": "import pkg.a\n",
        "pkg/c.py": "from . import d\n", "pkg/d.py": "from .c import x\n",
        "pkg/e.py": "import pkg.a, pkg.c\n",
    })
    firsts = sorted(format_cycle(c).splitlines()[0] for c in find_cycles(graph))
    assert firsts == ["pkg.a -> pkg.b -> pkg.a", "pkg.c -> pkg.d -> pkg.c"]


def test_a_graph_without_circle_has_none(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "pkg/__init__.py": "from pkg.a import VALUE\n",  # a package importing its own module
        "pkg/a.py": "import os\nimport pkg\nVALUE = 1\n",  # pkg.a -> pkg, pkg -> pkg.a
        "pkg/b.py": "import json\nfrom pkg import a\nfrom pkg.b import nothing\n",
    })
    assert graph["pkg.b"] == [Arrow("pkg.b", "pkg.a", 2)]  # itself and the stdlib are no arrows
    assert [format_cycle(c).splitlines()[0] for c in find_cycles(graph)] == ["pkg -> pkg.a -> pkg"]


def test_names_resolve_to_submodules_where_they_are_modules(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/sub/__init__.py": "from . import leaf\nfrom .leaf import NAME\n",
        "pkg/sub/leaf.py": "NAME = 1\n",
        "pkg/top.py": ("from pkg.sub import leaf, NAME\nfrom pkg import sub\n"
                       "import pkg.sub.leaf as alias\nfrom pkg.sub.leaf import *\n"),
        "pkg/sub/deep.py": "from .. import top\nfrom ..sub import leaf\nimport pkg.sub.missing\n",
    })
    assert [a.target for a in graph["pkg.sub"]] == ["pkg.sub.leaf", "pkg.sub.leaf"]
    assert [a.target for a in graph["pkg.top"]] == [
        "pkg.sub.leaf", "pkg.sub", "pkg.sub", "pkg.sub.leaf", "pkg.sub.leaf"]
    # a missing submodule counts as its deepest existing parent
    assert [a.target for a in graph["pkg.sub.deep"]] == ["pkg.top", "pkg.sub.leaf", "pkg.sub"]


def test_only_the_type_checking_branch_is_type_only(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "pkg/__init__.py": "", "pkg/x.py": "", "pkg/y.py": "",
        "pkg/a.py": ("import typing\nif typing.TYPE_CHECKING:\n    import pkg.x\n"
                     "else:\n    import pkg.y\n"),
    })
    assert [(a.target, a.type_only) for a in graph["pkg.a"]] == [("pkg.x", True),
                                                                ("pkg.y", False)]


def test_the_layer_rule_flags_arrows_up_and_across(tmp_path: Path) -> None:
    graph = _write(tmp_path, {
        "protocol/__init__.py": "", "protocol/wire.py": "from host import tool\n",
        "firmware_sim/__init__.py": "", "firmware_sim/node.py": "from protocol import wire\n",
        "host/__init__.py": "", "host/tool.py": "import firmware_sim.node\n",
        "workbench/cli/__init__.py": "", "workbench/cli/sim.py": "from firmware_sim import node\n",
        "tools/__init__.py": "", "tools/any.py": "import host.tool, firmware_sim.node\n",
    })
    rules = {key: ALLOWED[key] for key in ("protocol", "firmware_sim", "host", "workbench")}
    bad = [str(a) for a in layer_violations(graph, rules)]
    assert bad == ["host.tool -> firmware_sim.node (line 1)",
                   "protocol.wire -> host.tool (line 1)"]


def test_the_architecture_page_states_the_same_rule() -> None:
    """docs/architecture.md §2 lists every package with what it may import: the same table as
    ALLOWED, so the page cannot drift from what the test enforces."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## 2.", 1)[1].split("\n## 3.", 1)[0]
    for package, allowed in ALLOWED.items():
        row = re.search(rf"^\| `{package}` \| (.*) \|$", section, flags=re.MULTILINE)
        assert row, f"no row for {package}"
        listed = set(re.findall(r"`([a-z_]+)`", row.group(1)))
        assert listed == set(allowed), (package, listed)
