"""fcpid flash and fcpid image read against fcpid sim --flash --provision in another process:
a signed image flashes, is confirmed and survives a restart; unauthentic ones are refused
after the transfer and the drive keeps what it ran."""

from __future__ import annotations

import json
import struct
from dataclasses import replace
from pathlib import Path

import pytest

from host.client import DriveError
from host.flash import await_confirmation
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.frames import DriveState
from protocol.image import parse_image
from protocol.uds import Did
from tests.keys import altered_after_signing, design_offset
from tests.workbench import simproc
from workbench.cli import EXIT_FAILED, EXIT_IMAGE_REFUSED, EXIT_USAGE, main

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive


def read_image(bus: list[str], path: Path) -> dict:
    assert main(["image", "read", *bus, "--json", str(path)]) == 0
    return json.loads(path.read_text())


def test_signed_flash_confirm_restart_and_unauthentic_images_refused(
        tmp_path: Path, reference_params: ControllerParams, capsys, monkeypatch) -> None:
    monkeypatch.delenv("FCPID_KEYS", raising=False)
    keys, other = tmp_path / "keys", tmp_path / "other"
    assert main(["keys", "generate", str(keys)]) == 0
    assert main(["keys", "generate", str(other)]) == 0
    new = build_controller_image(replace(reference_params, kp=6.25))
    files = {name: tmp_path / f"{name}.fcpimg" for name in (
        "unsigned", "signed", "other key", "altered", "lower counter", "foreign")}
    files["unsigned"].write_bytes(new.to_bytes())

    def sign(source: Path, target: Path, key_dir: Path, counter: int) -> None:
        assert main(["image", "sign", str(source), "--key", str(key_dir / "signing.key"),
                     "-o", str(target), "--security-counter", str(counter)]) == 0

    sign(files["unsigned"], files["signed"], keys, 3)
    sign(files["unsigned"], files["other key"], other, 3)
    sign(files["unsigned"], files["lower counter"], keys, 2)
    files["altered"].write_bytes(altered_after_signing(
        files["signed"].read_bytes(), design_offset(new.to_bytes()) + 3))
    files["foreign"].write_bytes(build_controller_image(
        replace(reference_params, axis_id=9)).to_bytes())
    flash_file = tmp_path / "drive.flash"
    provision = ["--flash", str(flash_file), "--provision", str(keys)]
    with simproc.sim_process(tmp_path, *provision, name="first") as (port, *_):
        bus = simproc.bus_args(port)
        factory = read_image(bus, tmp_path / "factory.json")
        assert main(["flash", str(files["foreign"]), "--dry-run", *bus]) == EXIT_IMAGE_REFUSED
        # the same verdict without --dry-run, before anything is sent
        assert main(["flash", str(files["foreign"]), "--keys", str(keys), *bus]) == \
            EXIT_IMAGE_REFUSED
        assert "would refuse the image: image is for axis 9" in capsys.readouterr().err
        capsys.readouterr()
        assert main(["flash", str(files["signed"]), *bus]) == EXIT_USAGE  # no keys given
        assert "needs the drive's keys" in capsys.readouterr().err
        assert main(["flash", str(files["signed"]), "--keys", str(other), *bus]) == EXIT_FAILED
        assert "not this drive's keys" in capsys.readouterr().err
        result_file = tmp_path / "flash.json"
        monkeypatch.setenv("FCPID_KEYS", str(keys))  # the other way to name the keys
        assert main(["flash", str(files["signed"]), *bus, "--json", str(result_file)]) == 0
        monkeypatch.delenv("FCPID_KEYS")
        result = json.loads(result_file.read_text())
        assert {"bytes", "seconds", "bytes_per_s", "crc32", "slot"} <= set(result)
        # the image CRC covers the header: the counter the signing set is in it
        assert result["crc32"] == f"0x{parse_image(files['signed'].read_bytes()).crc32:08x}"
        # fcpid flash waited until the drive confirmed the trial image (in virtual time the
        # sim pauses once the last host leaves: a trial left behind would never run its
        # healthy periods and a restart would roll it back)
        assert result["slot"] == "B" and result["state"] == "confirmed"
        assert result["bytes"] == files["signed"].stat().st_size
        running = read_image(bus, tmp_path / "read.json")
        assert running["trial"] is False and running["security_counter"] == 3
        flashed_crc = running["crc32"]
        assert flashed_crc == result["crc32"] != factory["crc32"]
        assert running["raw"]["kp_q23"] == new.coefficients.kp_q23
        for name, says in (("unsigned", "not signed (NRC 0x54)"),
                           ("other key", "signed by another key than the drive's (NRC 0x52)"),
                           ("altered", "does not verify (altered after signing) (NRC 0x51)"),
                           ("lower counter", "the highest the drive confirmed (NRC 0x50)")):
            capsys.readouterr()
            assert main(["flash", str(files[name]), "--keys", str(keys), *bus]) == \
                EXIT_IMAGE_REFUSED, name
            assert says in capsys.readouterr().err, name
            after = read_image(bus, tmp_path / f"after-{name}.json")
            # the image CRC does not cover the header's counter (the header carries its own
            # CRC, and a CRC over data followed by its CRC is a constant): compare it too
            assert (after["crc32"], after["security_counter"], after["slot"], after["trial"]) \
                == (flashed_crc, 3, "B", False), name
    # a new emulator process from the same flash file boots what was flashed
    with simproc.sim_process(tmp_path, *provision, name="second") as (port, *_):
        again = read_image(simproc.bus_args(port), tmp_path / "read2.json")
        assert (again["crc32"], again["slot"]) == (flashed_crc, "B")


def test_an_unprovisioned_sim_cannot_be_flashed(tmp_path: Path, capsys,
                                                reference_params: ControllerParams) -> None:
    keys = tmp_path / "keys"
    assert main(["keys", "generate", str(keys)]) == 0
    image = tmp_path / "i.fcpimg"
    image.write_bytes(build_controller_image(reference_params).to_bytes())
    signed = tmp_path / "s.fcpimg"
    assert main(["image", "sign", str(image), "--key", str(keys / "signing.key"),
                 "-o", str(signed)]) == 0
    with simproc.sim_process(tmp_path, "--flash", str(tmp_path / "d.flash")) as (port, *_):
        capsys.readouterr()
        assert main(["flash", str(signed), "--keys", str(keys),
                     *simproc.bus_args(port)]) == EXIT_FAILED
        assert "not provisioned" in capsys.readouterr().err
    assert main(["sim", "--provision", str(tmp_path / "nowhere"), "--duration", "0.01"]) == \
        EXIT_USAGE
    assert main(["sim", "--allow-lower-security-counter", "--duration", "0.01"]) == EXIT_USAGE


class _ScriptedDrive:
    """What await_confirmation reads, answer by answer: (running CRC, slot, trial, state)."""

    def __init__(self, answers: list[tuple[int, int, int, DriveState]]) -> None:
        self.answers = answers
        self.now = answers[0]

    def read(self, did: int) -> bytes:
        if did == Did.ACTIVE_IMAGE_CRC:
            self.now = self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]
            return struct.pack(">I", self.now[0])
        return bytes(self.now[1:3])

    def state(self) -> DriveState:
        return self.now[3]


@pytest.mark.parametrize("answers,state", [
    ([(0xA, 1, 1, DriveState.SWITCH_ON_DISABLED), (0xA, 1, 0, DriveState.SWITCH_ON_DISABLED)],
     "confirmed"),
    ([(0xA, 1, 1, DriveState.SWITCH_ON_DISABLED), (0xB, 0, 0, DriveState.SWITCH_ON_DISABLED)],
     "rolled back"),
    ([(0xA, 1, 1, DriveState.SWITCH_ON_DISABLED), (0xA, 1, 1, DriveState.FAULT)],
     "faulted on trial"),
])
def test_flash_says_how_the_trial_ended(answers, state: str) -> None:
    flashed = {"crc32": "0x0000000a", "bytes": 100}
    result = await_confirmation(_ScriptedDrive(answers), flashed)
    assert result["state"] == state and result["bytes"] == 100


def test_a_trial_that_never_ends_is_an_error() -> None:
    drive = _ScriptedDrive([(0xA, 1, 1, DriveState.SWITCH_ON_DISABLED)])
    with pytest.raises(DriveError, match=r"did not confirm it within 0\.1 s"):
        await_confirmation(drive, {"crc32": "0x0000000a"}, timeout_s=0.1)


def test_an_image_for_another_axis_is_refused_with_exit_3_flashed_or_dry_run(
        tmp_path: Path, reference_params: ControllerParams, capsys) -> None:
    """``fcpid flash`` said exit 1 (a failure) where ``--dry-run`` and the docs say 3 (an
    image the drive refuses), and nothing reaches the slot either way."""
    keys = tmp_path / "keys"
    assert main(["keys", "generate", str(keys)]) == 0
    foreign = tmp_path / "axis9.fcpimg"
    foreign.write_bytes(build_controller_image(replace(reference_params, axis_id=9)).to_bytes())
    signed = tmp_path / "axis9-signed.fcpimg"
    assert main(["image", "sign", str(foreign), "--key", str(keys / "signing.key"),
                 "-o", str(signed)]) == 0
    with simproc.sim_process(tmp_path, "--provision", str(keys)) as (port, *_):
        bus = simproc.bus_args(port)
        before = read_image(bus, tmp_path / "before.json")
        capsys.readouterr()
        assert main(["flash", str(signed), "--dry-run", *bus]) == EXIT_IMAGE_REFUSED
        assert "image is for axis 9, drive is node 1" in capsys.readouterr().out
        assert main(["flash", str(signed), "--keys", str(keys), *bus]) == EXIT_IMAGE_REFUSED
        assert "image is for axis 9, drive is node 1" in capsys.readouterr().err
        after = read_image(bus, tmp_path / "after.json")
        assert (after["crc32"], after["slot"]) == (before["crc32"], before["slot"])
