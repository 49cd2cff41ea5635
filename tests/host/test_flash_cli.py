"""fcpid flash and fcpid image read against fcpid sim --flash in another process."""

from __future__ import annotations

import json
import struct
from dataclasses import replace
from pathlib import Path

import pytest

from host.cli import EXIT_IMAGE_REFUSED, main
from host.client import DriveError
from host.flash import await_confirmation
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.frames import DriveState
from protocol.uds import Did
from tests.host import simproc


def test_flash_restart_and_the_drive_runs_the_new_image(tmp_path: Path,
                                                        reference_params: ControllerParams
                                                        ) -> None:
    flash_file = tmp_path / "drive.flash"
    new = build_controller_image(replace(reference_params, kp=6.25))
    image_file = tmp_path / "new.fcpimg"
    image_file.write_bytes(new.to_bytes())
    foreign = tmp_path / "foreign.fcpimg"
    foreign.write_bytes(build_controller_image(replace(reference_params, axis_id=9)).to_bytes())
    with simproc.sim_process(tmp_path, "--flash", str(flash_file), name="first") as (port, *_):
        bus = simproc.bus_args(port)
        assert main(["flash", str(foreign), "--dry-run", *bus]) == EXIT_IMAGE_REFUSED
        result_file = tmp_path / "flash.json"
        assert main(["flash", str(image_file), *bus, "--json", str(result_file)]) == 0
        result = json.loads(result_file.read_text())
        assert {"bytes", "seconds", "bytes_per_s", "crc32", "slot"} <= set(result)
        assert result["crc32"] == f"0x{new.crc32:08x}" and result["slot"] == "B"
        read_file = tmp_path / "read.json"
        assert main(["image", "read", *bus, "--json", str(read_file)]) == 0
        read = json.loads(read_file.read_text())
        assert read["crc32"] == result["crc32"] and read["format_version"] == 1
        assert read["raw"]["kp_q23"] == new.coefficients.kp_q23
        assert result["state"] == "confirmed" and read["trial"] is False  # flash waited for it
    # a new emulator process from the same flash file boots what was flashed (in virtual time
    # it pauses when the last host leaves: before flash waited, the trial image never ran its
    # 1000 periods and the restart rolled back)
    with simproc.sim_process(tmp_path, "--flash", str(flash_file), name="second") as (port, *_):
        read_file = tmp_path / "read2.json"
        assert main(["image", "read", *simproc.bus_args(port), "--json", str(read_file)]) == 0
        again = json.loads(read_file.read_text())
        assert again["crc32"] == f"0x{new.crc32:08x}" and again["trial"] is False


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
