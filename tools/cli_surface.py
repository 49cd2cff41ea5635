"""The ``fcpid`` command-line surface as data: every command, option and help text.

    python tools/cli_surface.py --regenerate   # rewrite the snapshot from the live parser
    python tools/cli_surface.py                # compare, print the differences, exit 1 on any

The snapshot (``tests/host/data/cli_surface.json`` and the ``--help`` texts in
``tests/host/data/cli_help.txt``) is what users see; ``tests/host/test_cli_surface.py`` fails
when the live parser differs from it. Regenerate it only for a change to the surface that is
meant, and say so in the commit.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DATA = ROOT / "tests" / "host" / "data"
SURFACE_FILE = DATA / "cli_surface.json"
HELP_FILE = DATA / "cli_help.txt"
HELP_COLUMNS = 100
"""Terminal width the help texts are formatted at (argparse reads ``$COLUMNS``)."""
HELP_SEPARATOR = "=" * 20


def _plain(value: Any) -> Any:
    """A JSON value for an argparse attribute: paths inside the checkout relative to it (the
    snapshot must not depend on where the repository is), callables and other objects by name."""
    if value is None or isinstance(value, bool | int | float):
        return value
    if isinstance(value, str | Path):
        text = str(value)
        root = str(ROOT) + os.sep
        return "<repo>/" + text[len(root):] if text.startswith(root) else text
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if callable(value):
        return getattr(value, "__name__", type(value).__name__)
    return repr(value)


def _subcommands(parser: argparse.ArgumentParser) -> argparse._SubParsersAction | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return None


def _action(action: argparse.Action, group_title: str | None) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "kind": type(action).__name__,
        "flags": list(action.option_strings),
        "dest": action.dest,
        "group": group_title,
        "default": _plain(action.default),
        "choices": _plain(list(action.choices)) if action.choices is not None else None,
        "nargs": _plain(action.nargs),
        "const": _plain(action.const),
        "required": action.required,
        "type": _plain(action.type),
        "help": action.help,
        "metavar": _plain(action.metavar),
    }
    if isinstance(action, argparse._SubParsersAction):
        entry["choices"] = list(action.choices)  # the names; each is a command of its own
        entry["choice_help"] = {a.dest: a.help for a in action._choices_actions}
    return entry


def _command(parser: argparse.ArgumentParser, help_text: str | None) -> dict[str, Any]:
    groups = {id(a): g.title for g in parser._action_groups for a in g._group_actions}
    handler_defaults = {k: _plain(v) for k, v in parser._defaults.items() if not callable(v)}
    return {
        "help": help_text,
        "prog": parser.prog,
        "usage": parser.usage,
        "description": parser.description,
        "epilog": parser.epilog,
        "has_handler": callable(parser._defaults.get("func")),
        "defaults": handler_defaults,
        "arguments": [_action(a, groups.get(id(a))) for a in parser._actions],
        "mutually_exclusive": [
            {"required": g.required, "dests": [a.dest for a in g._group_actions]}
            for g in parser._mutually_exclusive_groups],
    }


def walk(parser: argparse.ArgumentParser, path: str = "fcpid",
         help_text: str | None = None) -> Iterator[tuple[str, argparse.ArgumentParser, str | None]]:
    """Every (command path, parser, its help in the parent's list), the root first."""
    yield path, parser, help_text
    sub = _subcommands(parser)
    if sub is None:
        return
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, child in sub.choices.items():
        yield from walk(child, f"{path} {name}", helps.get(name))


def surface(parser: argparse.ArgumentParser) -> dict[str, Any]:
    """The structure of every command: its arguments, groups and subcommands."""
    return {path: _command(p, h) for path, p, h in walk(parser)}


@contextmanager
def _columns(columns: int) -> Iterator[None]:
    before = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(columns)
    try:
        yield
    finally:
        if before is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = before


def help_texts(parser: argparse.ArgumentParser) -> dict[str, str]:
    """``--help`` of every command at :data:`HELP_COLUMNS` columns."""
    with _columns(HELP_COLUMNS):
        return {path: p.format_help() for path, p, _ in walk(parser)}


def python_minor() -> str:
    """The Python whose argparse formatted the help texts (3.13 formats options differently)."""
    return f"{sys.version_info.major}.{sys.version_info.minor}"


def help_document(texts: dict[str, str]) -> str:
    """The help texts as one file, a header line before each."""
    return "".join(f"{HELP_SEPARATOR} {path} {HELP_SEPARATOR}\n{text}" for path, text in
                   texts.items())


def parse_help_document(text: str) -> dict[str, str]:
    """The inverse of :func:`help_document`."""
    texts: dict[str, str] = {}
    path = None
    for line in text.splitlines(keepends=True):
        if line.startswith(HELP_SEPARATOR + " ") and line.rstrip().endswith(HELP_SEPARATOR):
            path = line.strip().removeprefix(HELP_SEPARATOR).removesuffix(HELP_SEPARATOR).strip()
            texts[path] = ""
        elif path is not None:
            texts[path] += line
    return texts


def live_parser() -> argparse.ArgumentParser:
    from workbench.cli import build_parser

    return build_parser()


def snapshot_document(parser: argparse.ArgumentParser) -> dict[str, Any]:
    return {"help_python": python_minor(), "help_columns": HELP_COLUMNS,
            "commands": surface(parser)}


def dumps(document: Any) -> str:
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"


def regenerate() -> None:
    parser = live_parser()
    DATA.mkdir(parents=True, exist_ok=True)
    SURFACE_FILE.write_text(dumps(snapshot_document(parser)), encoding="utf-8")
    HELP_FILE.write_text(help_document(help_texts(parser)), encoding="utf-8")


def diff(expected: Any, actual: Any, name: str) -> str:
    """A unified diff of two JSON-able values (or two texts), empty when they are equal."""
    def lines(value: Any) -> list[str]:
        return (value if isinstance(value, str) else dumps(value)).splitlines(keepends=True)
    return "".join(difflib.unified_diff(lines(expected), lines(actual),
                                        f"{name} (snapshot)", f"{name} (live parser)"))


def differences() -> str:
    """Every difference between the snapshot and the live parser, as unified diffs."""
    parser = live_parser()
    snapshot = json.loads(SURFACE_FILE.read_text(encoding="utf-8"))
    found = diff(snapshot["commands"], surface(parser), SURFACE_FILE.name)
    if snapshot["help_python"] == python_minor():
        found += diff(HELP_FILE.read_text(encoding="utf-8"),
                      help_document(help_texts(parser)), HELP_FILE.name)
    return found


if __name__ == "__main__":
    command = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    command.add_argument("--regenerate", action="store_true",
                         help="rewrite the snapshot from the live parser")
    if command.parse_args().regenerate:
        regenerate()
        print(f"wrote {SURFACE_FILE.relative_to(ROOT)} and {HELP_FILE.relative_to(ROOT)}")
    else:
        found = differences()
        sys.stdout.write(found or "the CLI surface matches the snapshot\n")
        sys.exit(1 if found else 0)
