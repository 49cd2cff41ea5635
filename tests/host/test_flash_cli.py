"""fcpid flash and fcpid image read against fcpid sim --flash in another process."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from host.cli import EXIT_IMAGE_REFUSED, main
from host.image_builder import build_controller_image
from host.params import ControllerParams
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
    # a new emulator process from the same flash file boots what was flashed
    with simproc.sim_process(tmp_path, "--flash", str(flash_file), name="second") as (port, *_):
        read_file = tmp_path / "read2.json"
        assert main(["image", "read", *simproc.bus_args(port), "--json", str(read_file)]) == 0
        assert json.loads(read_file.read_text())["crc32"] == f"0x{new.crc32:08x}"
