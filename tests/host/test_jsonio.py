"""Every output file is written through a fresh temporary file: nothing planted beside the
target redirects the write, a failure leaves neither half a file nor a temporary one, and the
file gets the mode any file of the user gets."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from host.jsonio import write_atomically, write_json


def _names(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


def test_a_link_planted_at_the_temporary_name_redirects_nothing(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json.tmp").symlink_to(victim)  # the name the write once went through
    write_json(str(out / "report.json"), {"a": 1})
    assert victim.read_text() == "precious\n"
    assert json.loads((out / "report.json").read_text()) == {"a": 1}
    assert (out / "report.json.tmp").is_symlink()  # not ours: left as it was
    assert _names(out) == {"report.json", "report.json.tmp"}


def test_a_link_at_the_target_is_replaced_not_followed(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    target = tmp_path / "report.md"
    target.symlink_to(victim)
    write_atomically(target, "# report\n")
    assert victim.read_text() == "precious\n"
    assert not target.is_symlink() and target.read_text() == "# report\n"


@pytest.mark.parametrize("failure", [OSError(28, "No space left on device"),
                                     KeyboardInterrupt()])
def test_a_failed_write_leaves_the_old_file_and_no_temporary_one(
        tmp_path: Path, monkeypatch, failure: BaseException) -> None:
    target = tmp_path / "result.json"
    target.write_text('{"old": true}\n')

    def fail(*_: object) -> None:
        raise failure

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(type(failure)):
        write_json(str(target), {"new": True})
    assert target.read_text() == '{"old": true}\n'
    assert _names(tmp_path) == {"result.json"}


def test_a_target_that_is_a_directory_leaves_no_temporary_file(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    with pytest.raises(OSError):
        write_atomically(tmp_path / "taken", b"x")
    assert _names(tmp_path) == {"taken"}


def test_the_mode_is_the_umask_s_unless_the_caller_says(tmp_path: Path) -> None:
    before = os.umask(0o022)
    try:
        write_atomically(tmp_path / "report.json", "{}\n")
        write_atomically(tmp_path / "secret", b"s", mode=0o600)
        os.umask(0o077)
        write_atomically(tmp_path / "private.json", "{}\n")
    finally:
        os.umask(before)
    assert stat.S_IMODE((tmp_path / "report.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "secret").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "private.json").stat().st_mode) == 0o600


def test_parent_directories_are_created_and_bytes_written_as_they_are(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "image.fcpimg"
    write_atomically(target, bytes(range(256)))
    assert target.read_bytes() == bytes(range(256))
    assert _names(target.parent) == {"image.fcpimg"}
