"""What ``fcpid sim`` starts (workbench/simulate.py): a drive's provisioning is always the command
line's and shown at start-up, and its flash file is readable by its owner only."""

from __future__ import annotations

from pathlib import Path

from firmware_sim.flash import Flash, read_provisioning
from workbench.cli import EXIT_USAGE, main


def sim(*args: str) -> int:
    return main(["sim", "--duration", "0.01", *args])


def test_provisioning_is_explicit_and_shown_at_start_up(tmp_path: Path, capsys) -> None:
    keys, flash = tmp_path / "keys", tmp_path / "drive.flash"
    assert main(["keys", "generate", str(keys)]) == 0
    capsys.readouterr()
    assert sim("--flash", str(flash), "--provision", str(keys),
               "--allow-lower-security-counter") == 0
    shown = capsys.readouterr().out
    assert "lower security counters ALLOWED" in shown and f"keys from {keys}" in shown
    assert read_provisioning(Flash(flash)).allow_lower_security_counter
    before = flash.read_bytes()
    # the flash keeps the keys, but a sim started without --provision does not take them
    assert sim("--flash", str(flash)) == EXIT_USAGE
    said = capsys.readouterr().err
    assert "is a provisioned drive's flash" in said and "--provision DIR" in said
    assert "lower security counters ALLOWED" in said
    assert flash.read_bytes() == before  # left as it was
    # the flag is the command line's too: without it the drive refuses lower counters again
    assert sim("--flash", str(flash), "--provision", str(keys)) == 0
    assert "lower security counters refused" in capsys.readouterr().out
    assert not read_provisioning(Flash(flash)).allow_lower_security_counter
    assert sim() == 0
    assert "unprovisioned: nothing can unlock it" in capsys.readouterr().out


def test_the_flash_file_is_readable_by_its_owner_only(tmp_path: Path, capsys) -> None:
    flash = tmp_path / "drive.flash"
    assert sim("--flash", str(flash)) == 0
    assert flash.stat().st_mode & 0o777 == 0o600
    flash.chmod(0o644)  # as a copy under the usual umask leaves it
    capsys.readouterr()
    assert sim("--flash", str(flash)) == 0
    assert flash.stat().st_mode & 0o777 == 0o600
    assert "mode 0644 narrowed to 0600" in capsys.readouterr().err


def test_a_flash_file_of_an_older_fcpid_is_refused_and_left(tmp_path: Path, capsys) -> None:
    path = tmp_path / "old.flash"
    flash = Flash(path)
    flash.program(0, b"FCBR" + bytes(12))  # a boot record without verified digests
    before = path.read_bytes()
    assert sim("--flash", str(path)) == EXIT_USAGE
    assert "older fcpid" in capsys.readouterr().err
    assert path.read_bytes() == before
