"""What every ``fcpid`` command shares (``workbench/cli/common.py``): numbers and output paths are
checked as the command line is parsed, before any work, and every refusal is one line,
``error: ...``, exit code 2, naming the option."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest

from host.params import REFERENCE_PARAMS
from tools.cli_surface import walk
from workbench.cli import EXIT_USAGE, build_parser, main
from workbench.cli.common import (
    node_id,
    non_negative_float,
    output_directory,
    output_file,
    positive_float,
    positive_int,
    seed,
)

ROOT = Path(__file__).resolve().parents[2]
IMAGE = str(ROOT / "tests" / "vectors" / "fcpid.fcpimg")
PARAMS = str(REFERENCE_PARAMS)
SPEC = str(ROOT / "docs" / "campaigns" / "friction_drift.toml")
VIRTUAL = ["-i", "virtual", "-c", "fcpid-test-nobody"]

OUTPUT_TYPES = {output_file, output_directory}
OUTPUT_DESTS = {"json", "output", "out", "build_image"}
"""The destinations of every option naming a file or directory a command writes."""


def _one_line_usage_error(capsys, *names: str) -> str:
    message = capsys.readouterr().err
    assert message.startswith("error: ") and message.count("\n") == 1, message
    for name in names:
        assert name in message, (name, message)
    return message


def _commands() -> list:
    return [pytest.param(path, parser, id=path)
            for path, parser, _ in walk(build_parser()) if parser._defaults.get("func")]


# -- numbers ----------------------------------------------------------------------------------
@pytest.mark.parametrize("argv,option", [
    # a traceback before (division by zero, overflow, a key python-can does not know)
    (["image", "inspect", IMAGE, "--t-yh", "0"], "--t-yh"),
    (["telemetry", "record", *VIRTUAL, "--duration", "1", "--period", "0", "-o", "t.blf"],
     "--period"),
    (["bench", "--ticks", "0"], "--ticks"),
    # nonsense that ran, and exited 0 (or failed after 25 s of work)
    (["image", "inspect", IMAGE, "--t-yh", "-1"], "--t-yh"),
    (["image", "inspect", IMAGE, "--t-yh", "nan"], "--t-yh"),
    (["image", "inspect", IMAGE, "--t-yh", "inf"], "--t-yh"),
    (["monitor", *VIRTUAL, "--duration", "-1"], "--duration"),
    (["telemetry", "record", *VIRTUAL, "--duration", "-1", "-o", "t.blf"], "--duration"),
    (["telemetry", "record", *VIRTUAL, "--duration", "1", "--period", "-1", "-o", "t.blf"],
     "--period"),
    (["tune", "--steps", "0"], "--steps"),
    (["identify", "--max-speed", "0"], "--max-speed"),
    (["identify", "--max-torque", "-1"], "--max-torque"),
    (["identify", "--max-travel", "nan"], "--max-travel"),
    (["identify", "--repeats", "0"], "--repeats"),
    (["identify", "--seed", "-1"], "--seed"),
    (["experiment", "square", "--seed", "65536"], "--seed"),
    (["demo", "--seed", "x"], "--seed"),
    (["campaign", SPEC, "--workers", "0"], "--workers"),
    (["bench", "--socketcand-seconds", "-1"], "--socketcand-seconds"),
    (["image", "build", "--params", PARAMS, "-o", "x.fcpimg", "--lut-points", "1"],
     "--lut-points"),
    (["image", "sign", IMAGE, "--key", "k", "-o", "s.fcpimg", "--security-counter", "70000"],
     "--security-counter"),
    (["image", "read", *VIRTUAL, "--node", "0"], "--node"),
    (["flash", IMAGE, "--dry-run", *VIRTUAL, "--node", "128"], "--node"),
    (["protocol", "dbc", "-o", "x.dbc", "--node", "200"], "--node"),
    (["monitor", "-i", "virtual", "-b", "0"], "-b/--bitrate"),
    (["sim", "--duration", "inf"], "--duration"),
    (["sim", "--duration", "-1"], "--duration"),
    (["sim", "--node", "0", "--duration", "1"], "--node"),
])
def test_a_number_out_of_range_is_refused_as_the_line_is_parsed(argv: list[str], option: str,
                                                                 capsys, tmp_path: Path,
                                                                 monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == EXIT_USAGE
    _one_line_usage_error(capsys, f"argument {option}", f"fcpid {argv[0]}")
    assert list(tmp_path.iterdir()) == []  # nothing was written: no work was done


@pytest.mark.parametrize("command,parser", _commands())
def test_no_command_takes_an_unchecked_number(command: str, parser) -> None:
    loose = [a.option_strings or [a.dest] for a in parser._actions if a.type in (int, float)]
    assert loose == [], f"{command}: give these a type of workbench/cli/common.py"


@pytest.mark.parametrize("check,good,bad", [
    (positive_float, ["1e-3", "2", "1e300"], ["0", "-1", "nan", "inf", "-inf", "x", ""]),
    (non_negative_float, ["0", "0.5"], ["-1e-9", "nan", "inf"]),
    (positive_int, ["1", "200000"], ["0", "-1", "1.5", "x"]),
    (node_id, ["1", "127"], ["0", "128"]),
    (seed, ["0", "65535"], ["-1", "65536"]),
])
def test_the_number_types(check, good: list[str], bad: list[str]) -> None:
    for text in good:
        assert check(text) == float(text)
    for text in bad:
        with pytest.raises(argparse.ArgumentTypeError, match="expected"):
            check(text)


def test_a_misspelt_bus_argument_is_a_usage_error(capsys) -> None:
    assert main(["monitor", "-i", "socketcand", "-c", "can0", "--bus-kwargs",
                 "hots=127.0.0.1", "port=29536"]) == EXIT_USAGE
    _one_line_usage_error(capsys, "cannot open the CAN bus", "hots=127.0.0.1", "--bus-kwargs")
    assert main(["monitor", "-i", "socketcand", "-c", "can0", "--bus-kwargs",
                 "host=127.0.0.1", "port=notaport"]) == EXIT_USAGE
    _one_line_usage_error(capsys, "port=notaport")


# -- output paths -----------------------------------------------------------------------------
@pytest.fixture()
def unwritable(tmp_path: Path) -> dict[str, str]:
    """Paths no command can write (as root too: os.access grants root everything)."""
    plain = tmp_path / "plain.txt"
    plain.write_text("a file\n")
    return {"under a file": str(plain / "x.json"), "a directory": str(tmp_path),
            "a file as directory": str(plain), "under a file, deeper": str(plain / "a" / "b")}


FILE_OPTIONS = [
    ["image", "build", "--params", PARAMS, "-o", "{}"],
    ["image", "build", "--params", PARAMS, "-o", "ok.fcpimg", "--json", "{}"],
    ["image", "inspect", IMAGE, "--json", "{}"],
    ["image", "replay", IMAGE, "--inputs", "in.csv", "-o", "{}"],
    ["image", "replay", IMAGE, "--inputs", "in.csv", "--json", "{}"],
    ["image", "sign", IMAGE, "--key", "k", "-o", "{}"],
    ["image", "read", *VIRTUAL, "--json", "{}"],
    ["platform", "check", "--json", "{}"],
    ["tune", "-o", "{}"],
    ["tune", "--json", "{}"],
    ["identify", "--json", "{}"],
    ["identify", "--build-image", "{}"],
    ["experiment", "square", "--json", "{}"],
    ["campaign", SPEC, "--json", "{}"],
    ["demo", "--json", "{}"],
    ["monitor", *VIRTUAL, "--json", "{}"],
    ["telemetry", "record", *VIRTUAL, "--duration", "1", "-o", "{}"],
    ["telemetry", "record", *VIRTUAL, "--duration", "1", "-o", "t.blf", "--json", "{}"],
    ["protocol", "dbc", "-o", "{}"],
    ["flash", IMAGE, "--dry-run", *VIRTUAL, "--json", "{}"],
    ["bench", "--json", "{}"],
]
DIRECTORY_OPTIONS = [
    ["keys", "generate", "{}"],
    ["identify", "--out", "{}"],
    ["experiment", "square", "--out", "{}"],
    ["campaign", SPEC, "--out", "{}"],
    ["demo", "--out", "{}"],
]


def _short(argv: list[str]) -> str:
    return " ".join(Path(a).name if a.startswith("/") else a for a in argv)


def _option(argv: list[str]) -> str:
    at = argv.index("{}")
    return f"argument {argv[at - 1]}" if argv[at - 1].startswith("-") else "argument directory"


@pytest.mark.parametrize("argv", FILE_OPTIONS, ids=_short)
@pytest.mark.parametrize("where", ["under a file", "a directory"])
def test_an_output_file_that_cannot_be_written_is_refused_first(
        argv: list[str], where: str, unwritable: dict[str, str], capsys, monkeypatch,
        tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main([unwritable[where] if a == "{}" else a for a in argv]) == EXIT_USAGE
    _one_line_usage_error(capsys, _option(argv), unwritable[where])
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize("argv", DIRECTORY_OPTIONS, ids=_short)
@pytest.mark.parametrize("where", ["a file as directory", "under a file, deeper"])
def test_an_output_directory_that_cannot_be_made_is_refused_first(
        argv: list[str], where: str, unwritable: dict[str, str], capsys, monkeypatch,
        tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main([unwritable[where] if a == "{}" else a for a in argv]) == EXIT_USAGE
    _one_line_usage_error(capsys, _option(argv), unwritable[where])
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize("command,parser", _commands())
def test_every_output_option_is_checked_first(command: str, parser) -> None:
    unchecked = [a.option_strings or [a.dest] for a in parser._actions
                 if (a.dest in OUTPUT_DESTS or (command == "fcpid keys generate"
                                                and a.dest == "directory"))
                 and a.type not in OUTPUT_TYPES]
    assert unchecked == [], f"{command}: give these output_file or output_directory"


def test_flash_with_an_unwritable_json_never_talks_to_the_drive(tmp_path: Path,
                                                               capsys) -> None:
    """The flash went through and was confirmed, then the command exited 2 on --json: a
    script read a failed flash. Now nothing reaches the bus."""
    channel = f"fcpid-flash-{uuid.uuid4().hex}"
    plain = tmp_path / "plain.txt"
    plain.write_text("a file\n")
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as drive:
        assert main(["flash", IMAGE, "--dry-run", "-i", "virtual", "-c", channel,
                     "--json", str(plain / "result.json")]) == EXIT_USAGE
        assert drive.recv(timeout=0.2) is None
    _one_line_usage_error(capsys, "argument --json", "is not a directory")


def test_good_output_paths_pass_and_standard_output_is_one(tmp_path: Path) -> None:
    assert output_file("-") == "-"
    for path in (tmp_path / "x.json", tmp_path / "new" / "deeper" / "x.json"):
        assert output_file(str(path)) == str(path)
        assert output_directory(str(path.parent)) == str(path.parent)
    assert output_directory(str(tmp_path)) == str(tmp_path)


def test_a_command_that_simulates_nothing_never_loads_a_c_engine() -> None:
    """The automatic default (c where installed) is resolved only where an engine is needed:
    ``fcpid image inspect`` neither builds nor loads the C libraries."""
    vector = Path(__file__).resolve().parents[1] / "vectors" / "fcpid.fcpimg"
    code = ("import sys, workbench.cli as cli; "
            f"status = cli.main(['image', 'inspect', {str(vector)!r}]); "
            "print(status, 'firmware.host' in sys.modules, 'firmware.plant' in sys.modules, "
            "file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={k: v for k, v in os.environ.items()
                                           if k != "FCPID_ENGINE"})
    assert done.stderr.strip().splitlines()[-1] == "0 False False", done.stderr
