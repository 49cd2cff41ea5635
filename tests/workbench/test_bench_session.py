"""A bench as a user has it: ``fcpid sim --realtime`` already running in its own process,
``fcpid monitor`` attached in another, and the tools a user runs against them over
socketcand: services, telemetry, a flash, and a restart that boots what was flashed."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from host.image_builder import build_controller_image
from host.params import ControllerParams
from tests.workbench import simproc
from workbench.cli import EXIT_FAILED, main

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive


def _monitor(port: int, report: Path, log: Path) -> subprocess.Popen:
    """``fcpid monitor`` on drive 1 in a process of its own, until stopped."""
    return subprocess.Popen(
        [sys.executable, "-m", "workbench.cli", "monitor", *simproc.bus_args(port), "--json",
         str(report)], stdout=subprocess.DEVNULL, stderr=log.open("w"), text=True)


def _signed_image(tmp_path: Path, image, name: str = "new") -> tuple[Path, Path]:
    """(the key directory, the image signed with its key): what a provisioned drive takes."""
    keys = tmp_path / "keys"
    if not keys.exists():
        assert main(["keys", "generate", str(keys)]) == 0
    unsigned, signed = tmp_path / f"{name}.unsigned.fcpimg", tmp_path / f"{name}.fcpimg"
    unsigned.write_bytes(image.to_bytes())
    assert main(["image", "sign", str(unsigned), "--key", str(keys / "signing.key"), "-o",
                 str(signed)]) == 0
    return keys, signed


def _read(port: int, out: Path) -> dict:
    assert main(["image", "read", *simproc.bus_args(port), "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_services_telemetry_and_a_flash_against_a_running_real_time_drive(
        tmp_path: Path, reference_params: ControllerParams) -> None:
    """Every service answers a host that joins a drive already running in real time with a
    monitor attached; telemetry records at full rate; the flash ends confirmed, and a new
    emulator from the same flash file, in real time again, boots the new image."""
    flash_file = tmp_path / "drive.flash"
    new = build_controller_image(replace(reference_params, kp=6.5))
    keys, image = _signed_image(tmp_path, new)
    provision = ("--flash", str(flash_file), "--provision", str(keys))
    monitor_report, monitor_log = tmp_path / "monitor.json", tmp_path / "monitor.stderr"
    with simproc.sim_process(tmp_path, "--realtime", *provision,
                             name="first") as (port, _proc, _stats):
        monitor = _monitor(port, monitor_report, monitor_log)
        try:
            before = _read(port, tmp_path / "before.json")
            assert before["slot"] == "A" and before["services"]["requests"] > 30
            trace = tmp_path / "run.log"
            assert main(["telemetry", "record", *simproc.bus_args(port), "--duration", "0.5",
                         "--full-rate", "-o", str(trace), "--json",
                         str(tmp_path / "rec.json")]) == 0
            recorded = json.loads((tmp_path / "rec.json").read_text())
            assert recorded["complete"] and recorded["samples"] == recorded["ticks"] == 500
            flashed = tmp_path / "flash.json"
            assert main(["flash", str(image), *simproc.bus_args(port), "--keys", str(keys),
                         "--json", str(flashed)]) == 0
            result = json.loads(flashed.read_text())
            assert result["state"] == "confirmed" and result["trial"] is False
            after = _read(port, tmp_path / "after.json")
            assert after["crc32"] == result["crc32"] and after["slot"] == "B"
            assert after["trial"] is False
        finally:
            monitor.terminate()  # SIGTERM: it stops with its report
            monitor.wait(timeout=20)
    watched = json.loads(monitor_report.read_text())
    assert watched["frames"]["TELEMETRY_A"] > 0 and watched["emergencies"] == []
    assert watched["bus_error"] is None, monitor_log.read_text()
    with simproc.sim_process(tmp_path, "--realtime", *provision,
                             name="second") as (port, _proc, _stats):
        restarted = _read(port, tmp_path / "restarted.json")
    assert restarted["crc32"] == after["crc32"] and restarted["trial"] is False


def test_a_drive_that_dies_mid_flash_is_one_line_of_error(tmp_path: Path, capsys,
                                                          monkeypatch,
                                                          reference_params: ControllerParams
                                                          ) -> None:
    """The emulator is killed while the image is being downloaded: the host says it lost the
    bus and how far it got (not isotp's BlockingSendFailure with a traceback, nor a wait for
    its timeout on a closed connection)."""
    import host.flash

    real_flash = host.flash.flash_image
    # 8 KiB, as the images of the report: several transfer blocks
    keys, image = _signed_image(tmp_path, build_controller_image(
        replace(reference_params, kp=6.5), lut_points=1025))
    with simproc.sim_process(tmp_path, "--flash", str(tmp_path / "drive.flash"),
                             "--provision", str(keys)) as (port, proc, _stats):
        def dying(client, data, progress=None, **kwargs):
            def kill_at_2048(sent: int, total: int) -> None:
                if progress is not None:
                    progress(sent, total)
                if sent >= 2048 and proc.poll() is None:
                    proc.kill()
                    proc.wait()
            return real_flash(client, data, progress=kill_at_2048, **kwargs)

        monkeypatch.setattr(host.flash, "flash_image", dying)
        assert main(["flash", str(image), *simproc.bus_args(port), "--keys", str(keys)]) == \
            EXIT_FAILED
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert err.startswith("error: lost the CAN bus: the socketcand server closed the "
                          "connection (after 2048 of ")
    assert err.endswith("the drive keeps its running image)")


@pytest.mark.parametrize("node", [1, 3])
def test_three_axes_serve_every_node_with_a_monitor_attached(tmp_path: Path, node: int
                                                              ) -> None:
    """Three axes in real time (rig links): services on each node answer under the default
    telemetry of all three, while a monitor reads the bus."""
    with simproc.sim_process(tmp_path, "--realtime", "--node", "1", "--node", "2", "--node",
                             "3") as (port, _proc, _stats):
        monitor = _monitor(port, tmp_path / "monitor.json", tmp_path / "monitor.stderr")
        try:
            out = tmp_path / f"read{node}.json"
            assert main(["image", "read", *simproc.bus_args(port), "--node", str(node),
                         "--json", str(out)]) == 0
            assert json.loads(out.read_text())["axis_id"] == node
        finally:
            monitor.terminate()  # SIGTERM: it stops with its report
            monitor.wait(timeout=20)
