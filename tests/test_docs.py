"""The README and docs/ as a user meets them: generated tables in step with the code and the
recorded runs, every command shown a valid one, the quick ones run as shown, every local
link resolves, and the README's first screen is the guide, not a diary."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tools.readme_sections import ROOT, SECTIONS, Section, section_problem
from workbench.cli import build_parser

README = ROOT / "README.md"
DOCS = [*sorted((ROOT / "docs").glob("*.md")), README, ROOT / "CHANGELOG.md",
        ROOT / "protocol" / "SPEC.md"]
SH_BLOCK = re.compile(r"(<!-- runnable -->\n)?```sh\n(.*?)```", re.S)
ENV_ASSIGNMENT = re.compile(r"^[A-Z_][A-Z0-9_]*=\S*$")


def sh_blocks(text: str) -> list[tuple[bool, list[str]]]:
    """(marked runnable, its command lines) for every ```sh block, continuations joined and
    comments dropped."""
    blocks = []
    for match in SH_BLOCK.finditer(text):
        lines, pending = [], ""
        for raw in match.group(2).splitlines():
            line = pending + raw
            if line.endswith("\\"):
                pending = line[:-1] + " "
                continue
            pending = ""
            command = line.split(" #", 1)[0].strip()
            if command:
                lines.append(command)
        blocks.append((bool(match.group(1)), lines))
    return blocks


def fcpid_invocations(command: str) -> list[list[str]]:
    """The argument lists of every ``fcpid`` run in one shell line (``a && b``, ``X=1 fcpid``,
    ``.venv/bin/fcpid``, a trailing ``&``)."""
    found = []
    for part in re.split(r"&&|;|\|", command.rstrip("& ")):
        words = shlex.split(part)
        while words and ENV_ASSIGNMENT.match(words[0]):
            words = words[1:]
        if words and Path(words[0]).name == "fcpid":
            found.append(words[1:])
    return found


@pytest.mark.parametrize("generated", SECTIONS, ids=lambda s: s.name)
def test_every_generated_section_is_current(generated: Section) -> None:
    assert section_problem(generated) is None, \
        f"{section_problem(generated)}: run python tools/readme_sections.py"


def test_readme_starts_with_the_two_commands() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("# fcpid")
    assert lines[1:3] == ["", "```sh"] and lines[5] == "```"
    demo, tests = lines[3], lines[4]
    assert demo.endswith("fcpid demo --out out/demo") and "pip install" in demo
    assert "pip install -q -e '.[test]'" in tests and tests.endswith("python -m pytest -q -n auto")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert tests in ci, ".ci/run must run the README's test command"


def test_readme_first_screen_is_the_guide() -> None:
    """What it is, the two commands and the demo's table, within the first 50 lines."""
    first_screen = "\n".join(README.read_text(encoding="utf-8").splitlines()[:50])
    assert "toolkit" in first_screen
    assert "<!-- demo-results:begin" in first_screen


def test_readme_has_no_dated_history() -> None:
    text = README.read_text(encoding="utf-8")
    for pattern in (r"\b20\d\d-\d\d-\d\d\b", r"\bissue \d+", r"\bbefore (the|this|today)\b",
                    r"\bused to\b", r"\btoday\b", r"\bno longer\b"):
        assert not re.search(pattern, text, re.I), pattern


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_fcpid_command_shown_is_valid(doc: Path) -> None:
    """Every ``fcpid`` line of a shell block parses with the real command line: a renamed
    option or command fails here."""
    parser = build_parser()
    for _, commands in sh_blocks(doc.read_text(encoding="utf-8")):
        for command in commands:
            if "…" in command or "[" in command or "|" in command.replace("||", ""):
                continue  # a synopsis, not a command
            for argv in fcpid_invocations(command):
                try:
                    parser.parse_args(argv)
                except SystemExit as exc:
                    pytest.fail(f"{doc.name}: `fcpid {shlex.join(argv)}` does not parse "
                                f"(exit {exc.code})")


def test_the_readme_runnable_blocks_run_as_shown(tmp_path: Path) -> None:
    """The blocks marked ``<!-- runnable -->`` run in a fresh directory that sees the
    repository's files, in order, each command exiting 0."""
    for entry in ROOT.iterdir():
        if not entry.name.startswith(".") and entry.name not in {"out"}:
            (tmp_path / entry.name).symlink_to(entry)
    runnable = [c for marked, commands in sh_blocks(README.read_text(encoding="utf-8"))
                if marked for c in commands]
    assert len(runnable) >= 6
    env = {**os.environ, "COLUMNS": "100"}
    for command in runnable:
        for argv in fcpid_invocations(command):
            done = subprocess.run([sys.executable, "-m", "workbench.cli", *argv], cwd=tmp_path,
                                  env=env, capture_output=True, text=True, timeout=120)
            assert done.returncode == 0, f"`{command}`: {done.stderr[-2000:]}"
    assert (tmp_path / "signed.fcpimg").stat().st_size > (tmp_path / "table1.fcpimg").stat().st_size


LINK = re.compile(r"\]\(([^)#\s]+)(#[^)]*)?\)")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_local_link_resolves(doc: Path) -> None:
    for target, _ in LINK.findall(doc.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+://", target):
            continue
        assert (doc.parent / target).exists(), f"{doc.name} links to {target}"


def test_shell_block_reader_handles_continuations_and_env() -> None:
    blocks = sh_blocks("<!-- runnable -->\n```sh\nFCPID_KEYS=k/ fcpid flash a \\\n"
                       "    --dry-run  # comment\nls\n```\n```sh\nx && .venv/bin/fcpid demo &\n```")
    assert blocks == [(True, ["FCPID_KEYS=k/ fcpid flash a      --dry-run", "ls"]),
                      (False, ["x && .venv/bin/fcpid demo &"])]
    assert fcpid_invocations(blocks[0][1][0]) == [["flash", "a", "--dry-run"]]
    assert fcpid_invocations(blocks[1][1][0]) == [["demo"]]
    assert fcpid_invocations("ls") == []
