"""The fcpid CLI as a user runs it (in-process main(), real files)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from host.params import REFERENCE_PARAMS
from protocol.image import FORMAT_VERSION
from workbench.cli import EXIT_FAILED, EXIT_IMAGE_REFUSED, EXIT_USAGE, main


@pytest.fixture()
def built(tmp_path: Path) -> Path:
    out = tmp_path / "table1.fcpimg"
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o", str(out)]) == 0
    return out


def test_build_then_inspect_json_contract(built: Path, tmp_path: Path) -> None:
    report_path = tmp_path / "inspect.json"
    assert main(["image", "inspect", str(built), "--json", str(report_path)]) == 0
    r = json.loads(report_path.read_text())
    assert r["format_version"] == FORMAT_VERSION and r["security_counter"] == 0
    assert r["signature"] == {"signed": False, "key_fingerprint": None, "key_hash": None,
                              "trailer_bytes": 0}
    assert r["crc32"].startswith("0x") and r["period_s"] == 0.001
    for d, f_max in (("cw", 0.286), ("ccw", 0.359)):
        assert r["friction"][d]["f_max"] == f_max
        assert {"f_k", "omega_s", "m_v", "k1", "k2", "k3", "t_yh_s"} <= set(r["friction"][d])
    ff = r["feedforward"]
    speeds = ff["speed_rad_s"]
    assert min(speeds) < -0.03 and max(speeds) > 0.03  # covers ±10·omega_s
    assert max(speeds) > 0.99 * r["speed_fs_rad_s"]
    assert len(ff["torque_nm"]) == len(speeds)
    i = speeds.index(max(speeds))
    assert ff["torque_nm"][i] == pytest.approx(0.107 + 0.025 * speeds[i], abs=2e-4)
    assert ff["t_over_tyh"][0] == 0.0 and ff["t_over_tyh"][-1] == 1.0
    assert ff["torque_nm_cw"][0] == 0.0
    assert ff["torque_nm_cw"][-1] == pytest.approx(0.286, abs=1e-4)
    assert ff["torque_nm_ccw"][-1] == pytest.approx(-0.359, abs=1e-4)
    ps = r["presliding"]
    assert ps["dahl_exponent"] == 1.0 and ps["gain_cw"] == pytest.approx(6.0)  # 2·1500·4e-3/2
    for d, sign in (("cw", 1), ("ccw", -1)):
        curve = ps["curves"][d]
        torque, travel = curve["torque_nm"], curve["travel_rad"]
        top = len(travel) // 3
        # from rest the state rises towards eq 7 at omega_s, then falls back through zero
        # on the reversal and ends near the other direction's bound
        assert torque[0] == 0.0 and sign * torque[top] > 0.9 * sign * torque[top - 10] > 0
        assert sign * torque[-1] < 0 and abs(travel[-1]) == pytest.approx(travel[top] * sign,
                                                                         rel=0.01)
    assert r["raw"]["cw.presliding_k_q23"] == 6 << 23


def test_pid_preset_builds_baseline(tmp_path: Path) -> None:
    out = tmp_path / "pid.fcpimg"
    summary = tmp_path / "s.json"
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o", str(out),
                 "--controller", "pid", "--json", str(summary)]) == 0
    assert json.loads(summary.read_text())["features"] == []


@pytest.mark.parametrize("damage,code", [
    (lambda b: b[:100], "truncated"),
    (lambda b: b[:500] + bytes([b[500] ^ 4]) + b[501:], "crc"),
])
def test_inspect_refuses_damaged_images(built: Path, capsys, damage, code: str) -> None:
    built.write_bytes(damage(built.read_bytes()))
    assert main(["image", "inspect", str(built)]) == EXIT_IMAGE_REFUSED
    assert f"image refused ({code})" in capsys.readouterr().err


def test_missing_and_invalid_inputs_exit_with_usage_error(tmp_path: Path, capsys) -> None:
    assert main(["image", "inspect", str(tmp_path / "none.fcpimg")]) == EXIT_USAGE
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "p.toml"
    bad.write_text(REFERENCE_PARAMS.read_text().replace("f_k = 0.107", "f_k = -1"))
    assert main(["image", "build", "--params", str(bad), "-o", str(tmp_path / "x")]) == EXIT_USAGE
    assert "friction.cw.f_k" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_bus_that_cannot_be_opened_is_named_in_the_error(capsys) -> None:
    assert main(["monitor", "-i", "nosuch", "-c", "x"]) == EXIT_FAILED
    assert ("cannot open the CAN bus (interface=nosuch, channel=x): Unknown interface type"
            in capsys.readouterr().err)


@pytest.mark.parametrize("argv", [["monitor", "--duration", "1"],
                                  ["telemetry", "record", "--duration", "1", "-o", "t.blf"],
                                  ["image", "read"],
                                  ["flash", "tests/vectors/fcpid.fcpimg", "--dry-run"]])
def test_commands_without_an_embedded_emulator_ask_for_a_bus(argv: list[str], capsys,
                                                              monkeypatch) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    assert main(argv) == EXIT_USAGE
    message = capsys.readouterr().err
    assert message.startswith("error: fcpid ") and "needs the drive's bus: give -i/-c" in message


def test_bench_writes_json(tmp_path: Path) -> None:
    """Every figure docs/benchmarks.md's table quotes is in the JSON. The full demo it can
    time is left out (``test_demo`` runs the demo; here it would cost 90 s of suite)."""
    out = tmp_path / "bench.json"
    assert main(["bench", "--ticks", "2000", "--skip-demo", "--socketcand-seconds", "0.5",
                 "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["ticks"] == 2000 and "demo" not in figures
    assert figures["controller_ticks_per_s"]["fcpid"] > 0
    assert figures["controller_ticks_per_s"]["pid"] > 0
    assert figures["cosim"]["realtime_factor"] > 0
    assert figures["network"]["realtime_factor"] > 0 and 0 < figures["network"]["bus_load"] < 1
    assert figures["socketcand"]["lost_ticks"] == 0
    assert {"in_process", "socketcand"} <= set(figures["flash"])


def test_platform_check_json_contract(tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    assert main(["platform", "check", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for d in ("cw", "ccw"):
        ss = r["steady_state"][d]
        assert ss["speed_rad_s"][0] == pytest.approx(1e-4)
        assert len(ss["speed_rad_s"]) == len(ss["friction_nm"])
        assert all(f > 0 for f in ss["friction_nm"])
        assert ss["max_relative_error"] < 0.005
        assert r["breakaway_nm"][d] == pytest.approx(r["breakaway_configured_nm"][d], rel=0.03)


def test_platform_check_refuses_bad_file(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "p.toml"
    bad.write_text("[gyro]\nbandwith_hz = 5\n")
    assert main(["platform", "check", "--platform", str(bad)]) == EXIT_USAGE
    assert "unknown key gyro.bandwith_hz" in capsys.readouterr().err


@pytest.mark.both_drives
def test_sim_standalone_run_reports_json(tmp_path: Path) -> None:
    out = tmp_path / "sim.json"
    platform = Path(__file__).resolve().parents[1] / "data" / "still_platform.toml"
    assert main(["sim", "--platform", str(platform), "--duration", "0.5", "--node", "1",
                 "--node", "3", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["ticks"] == 500 and report["sim_time_s"] == pytest.approx(0.5)
    assert set(report["drives"]) == {"1", "3"}
    assert all(d["ticks"] == 500 and d["missed_sensor"] == 0 for d in report["drives"].values())


@pytest.mark.parametrize("argv,message", [
    (["sim"], "nothing to serve"),
    (["sim", "--node", "0", "--duration", "1"], "expected an integer 1..127"),
    (["sim", "--node", "2", "--node", "2", "--duration", "1"], "--node given twice"),
    (["sim", "--serve-socketcand", "127.0.0.1:notaport"], "is not [HOST:]PORT"),
])
def test_sim_usage_errors(argv: list[str], message: str, capsys) -> None:
    assert main(argv) == EXIT_USAGE
    assert message in capsys.readouterr().err


NOT_UTF8 = (b"[pid]\nkp = 1.0 # \xff\xfe\n", "not valid TOML (not UTF-8: byte 0xff at offset 17)")
HUGE = b"1" + b"0" * 40
TOO_LONG = "an integer of 41 digits is outside TOML's 64-bit integers"


@pytest.mark.parametrize("command,content,says", [
    (["image", "build", "-o", "x.fcpimg", "--params"], *NOT_UTF8),
    (["image", "build", "-o", "x.fcpimg", "--params"],
     REFERENCE_PARAMS.read_bytes().replace(b"kp = ", b"kp = " + HUGE + b" #"),
     f"pid.kp: {TOO_LONG}"),
    (["platform", "check", "--platform"], *NOT_UTF8),
    (["platform", "check", "--platform"], b"[gyro]\ndelay_samples = " + HUGE + b"\n",
     f"gyro.delay_samples: {TOO_LONG}"),
    (["campaign", "--out", "c", "--"], *NOT_UTF8),
    (["campaign", "--out", "c", "--"], b"[campaign]\nseeds = " + HUGE + b"\n",
     f"campaign.seeds: {TOO_LONG}"),
], ids=[f"{kind} {problem}" for kind in ("params", "platform", "campaign")
       for problem in ("not UTF-8", "overflow")])
def test_a_toml_file_that_is_not_utf8_or_overflows_is_named(
        tmp_path: Path, capsys, monkeypatch, command: list[str], content: bytes,
        says: str) -> None:
    """The file name was lost (a bare codec error), or a traceback (an integer too large
    for a float, or for a range)."""
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "odd.toml"
    bad.write_bytes(content)
    assert main([*command, str(bad)]) == EXIT_USAGE
    message = capsys.readouterr().err
    assert message.startswith(f"error: {bad}: ") and message.count("\n") == 1, message
    assert says in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["odd.toml"]


def test_a_value_too_large_for_the_image_names_the_params_file(tmp_path: Path,
                                                               capsys) -> None:
    bad = tmp_path / "p.toml"
    bad.write_bytes(REFERENCE_PARAMS.read_bytes().replace(b"kp = ", b"kp = 1e300 #"))
    assert main(["image", "build", "--params", str(bad), "-o", str(tmp_path / "x")]) == EXIT_USAGE
    assert capsys.readouterr().err.startswith(f"error: {bad}: pid.kp: ")
    assert not (tmp_path / "x").exists()


def test_protocol_dbc_writes_a_loadable_file(tmp_path: Path) -> None:
    import cantools

    out = tmp_path / "fcpid.dbc"
    assert main(["protocol", "dbc", "-o", str(out), "--node", "1", "--node", "2"]) == 0
    db = cantools.database.load_file(str(out))
    names = {m.name for m in db.messages}
    assert {"SYNC", "SENSOR_1", "TELEMETRY_D_2", "EMERGENCY_2"} <= names


def test_telemetry_record_refuses_unknown_trace_format(tmp_path: Path, capsys) -> None:
    assert main(["telemetry", "record", "-i", "virtual", "-c", "nothing", "--duration", "0.01",
                 "-o", str(tmp_path / "x.txt")]) == EXIT_USAGE
    assert "trace format by suffix" in capsys.readouterr().err


@pytest.mark.both_drives
def test_monitor_reports_state_and_rates(tmp_path: Path, fcpid_image) -> None:
    from firmware_sim.platform.config import reference_platform
    from workbench.embedded import EmbeddedEmulator

    out = tmp_path / "monitor.json"
    with EmbeddedEmulator(reference_platform().with_base("none"), {1: fcpid_image}) as emu:
        assert main(["monitor", "-i", "virtual", "-c", emu.channel, "--duration", "0.6",
                     "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["frames"]["SYNC"] > 100 and report["frames"]["TELEMETRY_A"] > 100
    assert report["heartbeat"]["state"] == 1  # switch-on disabled
    assert report["lost_ticks"] == 0 and report["emergencies"] == []


def test_monitor_counts_and_shows_values_the_protocol_lacks(tmp_path: Path, capsys) -> None:
    """A heartbeat with a state no drive defines (a newer drive, a faulty node) once ended
    the watch with exit 2 and no --json: it is counted and shown as a number instead."""
    import threading
    import uuid

    import can

    from protocol.frames import EMERGENCY, HEARTBEAT, Function, can_id

    channel = f"fcpid-monitor-{uuid.uuid4().hex}"
    out = tmp_path / "monitor.json"
    done = threading.Event()

    def odd_drive() -> None:
        with can.Bus(interface="virtual", channel=channel) as bus:
            while not done.is_set():
                bus.send(can.Message(arbitration_id=can_id(Function.HEARTBEAT, 1),
                                     data=HEARTBEAT.encode(99, 7, 42, 0, 4, 3),
                                     is_extended_id=False))
                bus.send(can.Message(arbitration_id=can_id(Function.EMERGENCY, 1),
                                     data=EMERGENCY.encode(0x1234, 1, 5, 0),
                                     is_extended_id=False))
                time.sleep(0.02)

    sender = threading.Thread(target=odd_drive, daemon=True)
    sender.start()
    try:
        assert main(["monitor", "-i", "virtual", "-c", channel, "--duration", "0.5",
                     "--json", str(out)]) == 0
    finally:
        done.set()
        sender.join(2)
    report = json.loads(out.read_text())
    assert report["heartbeat"]["state"] == 99
    unknown = report["unknown_values"]
    assert set(unknown) == {"HEARTBEAT.state", "HEARTBEAT.mode", "HEARTBEAT.sequencer",
                            "EMERGENCY.error_code"}
    assert unknown["HEARTBEAT.state"] == report["frames"]["HEARTBEAT"] > 5
    shown = capsys.readouterr().out
    assert "unknown 99" in shown and "unknown 7" in shown and "unknown 42" in shown
    assert "0x1234" in shown and "unknown HEARTBEAT.state values" in shown


# -- bad input to the CLI: each a clear one-line error or correct output ---------------------
def test_a_lut_of_one_point_is_a_usage_error(tmp_path: Path, capsys) -> None:
    target = tmp_path / "x.fcpimg"
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o", str(target),
                 "--lut-points", "1"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.strip() == ("error: fcpid image build: argument --lut-points: expected an "
                           "integer 2..1025, got '1' (see fcpid image build --help)")
    assert not target.exists()


def test_paths_and_section_names_with_brackets_are_printed_as_they_are(tmp_path: Path,
                                                                       capsys) -> None:
    odd = tmp_path / "run[/b]" / "x[red].fcpimg"  # rich read "[/b]" as markup and raised
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o", str(odd)]) == 0
    assert f"wrote {odd} (" in capsys.readouterr().out and odd.exists()
    bad = tmp_path / "p.toml"
    bad.write_text("[foo]\nx = 1\n")
    assert main(["image", "build", "--params", str(bad), "-o", str(tmp_path / "y")]) == EXIT_USAGE
    assert "unknown section [foo]" in capsys.readouterr().err  # the name was eaten


def test_json_to_standard_output_is_the_document_alone(tmp_path: Path, capsys) -> None:
    assert main(["image", "build", "--params", str(REFERENCE_PARAMS), "-o",
                 str(tmp_path / "x.fcpimg"), "--json", "-"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["format_version"] == FORMAT_VERSION  # nothing else on stdout
    assert "wrote" in captured.err


def test_dbc_says_how_many_messages_it_wrote(tmp_path: Path, capsys) -> None:
    import cantools

    out = tmp_path / "fcpid.dbc"
    assert main(["protocol", "dbc", "-o", str(out), "--node", "1", "--node", "2"]) == 0
    count = len(cantools.database.load_file(str(out)).messages)
    assert f"({count} messages)" in capsys.readouterr().out


def test_sim_refuses_a_flash_file_that_is_not_one_and_leaves_it(tmp_path: Path,
                                                               capsys) -> None:
    from firmware_sim.flash import FLASH_SIZE

    noise = tmp_path / "noise.flash"
    content = bytes((i * 151 + 7) % 251 for i in range(FLASH_SIZE))
    noise.write_bytes(content)
    assert main(["sim", "--flash", str(noise), "--duration", "0.01"]) == EXIT_USAGE
    assert "not a drive's flash file" in capsys.readouterr().err
    assert noise.read_bytes() == content


def test_piped_output_is_not_cut_to_80_columns(built: Path) -> None:
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "workbench.cli", "image", "inspect", str(built)],
                          capture_output=True, text=True, check=True, timeout=60)
    features = next(line for line in done.stdout.splitlines() if "features" in line)
    assert "static_zone" in features and "variable_integral" in features  # one row, whole
    assert "…" not in done.stdout and max(map(len, done.stdout.splitlines())) > 80


@pytest.mark.both_drives
def test_three_axes_fit_the_bus_with_the_plant_frames_on_their_links(tmp_path: Path) -> None:
    out = tmp_path / "three.json"
    platform = Path(__file__).resolve().parents[1] / "data" / "still_platform.toml"
    assert main(["sim", "--platform", str(platform), "--duration", "0.4", "--node", "1",
                 "--node", "2", "--node", "3", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["channels"]) == {"host", "rig1", "rig2", "rig3"}
    assert report["bus_load"] == pytest.approx(0.281, abs=0.002)  # worst-case stuffing
    assert report["bus_load_peak_period"] <= 0.7
    assert all(d["missed_sensor"] == 0 and d["ticks"] == 400 for d in report["drives"].values())
    shared = tmp_path / "shared.json"
    assert main(["sim", "--platform", str(platform), "--duration", "0.4", "--node", "1",
                 "--node", "2", "--node", "3", "--no-rig-links", "--json", str(shared)]) == 0
    assert json.loads(shared.read_text())["bus_load"] > 0.9  # the plant frames do not fit


@pytest.mark.parametrize("bus,present,absent", [
    ("drive", {"SYNC", "TELEMETRY_A_1", "HEARTBEAT_1"}, {"SENSOR_1", "ACTUATOR_1", "RIG_TRUTH_1"}),
    ("rig", {"SYNC", "SENSOR_1", "ACTUATOR_1"}, {"TELEMETRY_A_1", "RIG_TRUTH_1"}),
    ("host", {"SYNC", "TELEMETRY_A_1", "RIG_TRUTH_1"}, {"SENSOR_1", "ACTUATOR_1"}),
])
def test_dbc_of_one_bus(tmp_path: Path, bus: str, present: set, absent: set) -> None:
    import cantools

    out = tmp_path / f"{bus}.dbc"
    assert main(["protocol", "dbc", "-o", str(out), "--bus", bus]) == 0
    names = {m.name for m in cantools.database.load_file(str(out)).messages}
    assert present <= names and not absent & names
