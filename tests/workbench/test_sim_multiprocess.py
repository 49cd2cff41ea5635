"""fcpid sim in its own process, a host in this one over python-can's socketcand interface."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import can
import pytest

from host.client import DriveClient
from host.telemetry import record, recording_schedule
from protocol import frames as fr
from protocol.frames import SequencerState
from protocol.modes import ControlMode
from protocol.scaling import Scalings
from protocol.uds import SegmentSpec
from tests.workbench import simproc
from workbench.simulate import spawned_sim

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive


@pytest.fixture()
def sim_process(tmp_path: Path):
    with simproc.sim_process(tmp_path) as running:
        yield running


def test_host_process_reads_runs_a_sequence_and_records_without_loss(sim_process,
                                                                      tmp_path: Path) -> None:
    port, proc, stats = sim_process
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    try:
        with DriveClient(bus, node_id=1, timeout_s=5.0) as client:
            header = client.image_header()
            kp = client.read_parameter("kp_q23")
            assert kp > 0 and client.identity()["node_id"] == 1
            s = Scalings(header.speed_fs_urad_s * 1e-6, header.torque_fs_unm * 1e-6,
                         header.period_ns * 1e-9)
            client.enable()
            speed = s.speed_to_q31(0.02)
            segments = [SegmentSpec(int(ControlMode.SPEED), 6000, speed),
                        SegmentSpec(int(ControlMode.SPEED), 6000, -speed)]
            before = recording_schedule(client, 1, None)  # every tick, as --full-rate
            assert before == (fr.TELEMETRY_DIVIDER_DEFAULT, fr.TELEMETRY_MASK_DEFAULT)
            client.run_sequence(segments)
            result = record(bus, 1, 10_000, tmp_path / "telemetry.log", wall_timeout_s=120,
                            notifier=client.notifier)
            assert result["ticks"] == result["samples"] == 10_000
            assert result["lost_ticks"] == 0 and result["telemetry_divider"] == 1
            deadline = time.monotonic() + 60
            while client.sequence_results()["state"] == SequencerState.RUNNING:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            results = client.sequence_results()
            assert results["state"] == SequencerState.DONE and results["ticks_run"] == 12_000
            assert client.tick_counters()["missed_sensor"] == 0
            client.disable()
    finally:
        bus.shutdown()
    rows = (tmp_path / "telemetry.csv").read_text().splitlines()
    assert rows[0].startswith("tick,reference_rad_s,feedforward_nm,measured_rad_s")
    ticks = [int(r.split(",")[0]) for r in rows[1:]]
    assert ticks == list(range(ticks[0], ticks[0] + 10_000))  # contiguous: nothing lost
    proc.terminate()
    assert proc.wait(timeout=20) == 0, (tmp_path / "sim.stderr").read_text()
    report = json.loads(stats.read_text())
    assert report["drives"]["1"]["missed_sensor"] == 0 and report["ticks"] > 10_000


def test_an_experiment_over_socketcand_equals_the_embedded_one(tmp_path: Path) -> None:
    """Same image, same seed: the drive in another process, reached over socketcand, gives
    the figures of the embedded emulator to the last digit (armed starts, rig restarts)."""
    from workbench.cli import main

    image = tmp_path / "fcpid.fcpimg"
    assert main(["image", "build", "--params", str(simproc.ROOT / "host/data/params_table1.toml"),
                 "-o", str(image)]) == 0
    embedded = tmp_path / "embedded.json"
    assert main(["experiment", "square", "--image", str(image), "--platform", str(simproc.STILL),
                 "--seed", "7", "--json", str(embedded), "--out", str(tmp_path / "e")]) == 0
    remote = tmp_path / "remote.json"
    keys = tmp_path / "keys"  # switching the controller writes a parameter: security access
    assert main(["keys", "generate", str(keys)]) == 0
    with simproc.sim_process(tmp_path, "--image", str(image), "--provision", str(keys)) as \
            (port, _proc, _stats):
        assert main(["experiment", "square", "--seed", "7", "--json", str(remote),
                     "--out", str(tmp_path / "r"), "--keys", str(keys),
                     *simproc.bus_args(port)]) == 0
    a, b = json.loads(embedded.read_text()), json.loads(remote.read_text())
    assert a["square"] == b["square"] and a["square"]["steady_state_error_deg_s"] > 0


def test_sigterm_stops_a_sim_whose_host_stopped_reading(tmp_path: Path) -> None:
    """A host that never reads blocks every delivery; SIGTERM still ends the run cleanly,
    with its report written."""
    with simproc.sim_process(tmp_path) as (port, proc, stats):
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        try:
            sock.sendall(b"< open can0 >< rawmode >")
            deadline = time.monotonic() + 20
            while b"< ok >< ok >" not in sock.recv(64, socket.MSG_PEEK):
                assert time.monotonic() < deadline
                time.sleep(0.05)
            time.sleep(1.0)  # frames flow and back up: the simulation is held
            proc.terminate()
            assert proc.wait(timeout=20) == 0, (tmp_path / "sim.stderr").read_text()
        finally:
            sock.close()
    report = json.loads(stats.read_text())
    assert 0 < report["ticks"] < 2000  # held close behind the host, which read nothing
    assert report["ports"] == {f"socketcand:127.0.0.1:{port}":
                               {"clients": 1, "malformed_commands": 0,
                                "dropped_frames": 0, "stalled_clients": 0}}


def test_a_sim_that_cannot_start_is_reported_with_its_exit_code(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"did not start listening \(exit code 2\)"), \
            spawned_sim("--platform", str(tmp_path / "missing.toml")):
        pass
