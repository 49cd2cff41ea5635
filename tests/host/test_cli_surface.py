"""The ``fcpid`` commands, options and ``--help`` texts are what the snapshot says.

The snapshot is what users see, wherever the parser's code lives; a difference is a change
users see. Regenerate it (``python tools/cli_surface.py --regenerate``) only for a
change to the surface that is meant.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tools.cli_surface import (
    HELP_COLUMNS,
    HELP_FILE,
    ROOT,
    SURFACE_FILE,
    diff,
    help_texts,
    live_parser,
    parse_help_document,
    python_minor,
    surface,
)

SNAPSHOT = json.loads(SURFACE_FILE.read_text(encoding="utf-8"))
HELP = parse_help_document(HELP_FILE.read_text(encoding="utf-8"))


def _same(expected: object, actual: object, name: str) -> None:
    """Fail with the unified diff alone (not pytest's rendering of two large values)."""
    if actual != expected:
        pytest.fail(diff(expected, actual, name) or f"{name}: {actual!r}", pytrace=False)


@pytest.fixture(scope="module")
def live() -> dict:
    return surface(live_parser())


def test_the_command_list_is_unchanged(live: dict) -> None:
    _same(list(SNAPSHOT["commands"]), list(live), "commands")
    assert list(HELP) == list(SNAPSHOT["commands"])  # the two snapshot files agree


@pytest.mark.parametrize("command", list(SNAPSHOT["commands"]))
def test_every_option_of_a_command_is_unchanged(live: dict, command: str) -> None:
    _same(SNAPSHOT["commands"][command], live.get(command), command)


@pytest.fixture(scope="module")
def live_help() -> dict[str, str]:
    if SNAPSHOT["help_python"] != python_minor():
        pytest.skip(f"the help texts were formatted by Python {SNAPSHOT['help_python']}'s "
                    f"argparse, this is {python_minor()} (options are still compared above)")
    return help_texts(live_parser())


@pytest.mark.parametrize("command", list(HELP))
def test_every_help_text_is_unchanged(live_help: dict[str, str], command: str) -> None:
    _same(HELP[command], live_help.get(command, ""), command)


def test_the_installed_command_prints_the_same_help(live_help: dict[str, str]) -> None:
    """``python -m workbench.cli`` (the console script's own entry) in a process of its own:
    the package's ``__main__`` and the lazy imports of the handlers."""
    for command in ("fcpid", "fcpid image build", "fcpid sim"):
        args = command.split()[1:]
        done = subprocess.run([sys.executable, "-m", "workbench.cli", *args, "--help"], cwd=ROOT,
                              capture_output=True, text=True, timeout=60,
                              env={**os.environ, "COLUMNS": str(HELP_COLUMNS)})
        assert done.returncode == 0, done.stderr
        _same(HELP[command], done.stdout, command)


def test_a_difference_is_shown_as_a_readable_diff() -> None:
    changed = json.loads(json.dumps(SNAPSHOT["commands"]["fcpid flash"]))
    changed["arguments"][1]["help"] = "something else"
    shown = diff(SNAPSHOT["commands"]["fcpid flash"], changed, "fcpid flash")
    removed = [line for line in shown.splitlines() if line.startswith("-  ")]
    added = [line for line in shown.splitlines() if line.startswith("+  ")]
    assert [line.strip("- ") for line in removed] == ['"help": "controller image file",']
    assert [line.strip("+ ") for line in added] == ['"help": "something else",']


def test_the_help_loads_no_bus_plotting_signing_or_cluster_library() -> None:
    """The handlers import what they run inside themselves: ``fcpid --help`` (and a usage
    error) builds the parsers only, without python-can, udsoncan, matplotlib, cryptography or
    Dask, the slow imports of the commands."""
    probe = ("import sys\nfrom workbench.cli import main\ntry:\n    main(['--help'])\n"
             "except SystemExit:\n    pass\n"
             "print(sorted({m.split('.')[0] for m in sys.modules}))")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    loaded = set(json.loads(done.stdout.splitlines()[-1].replace("'", '"')))
    assert "host" in loaded  # the probe saw the modules
    assert loaded.isdisjoint({"can", "udsoncan", "isotp", "matplotlib", "cryptography",
                              "distributed", "dask", "cantools"}), loaded
