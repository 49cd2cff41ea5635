"""The drive node on the simulated bus: states, watchdog, sequencer, services, fuzzing."""

from __future__ import annotations

import random
import struct

import pytest

from firmware_sim.drive.sequencer import ramp_value
from protocol import frames as fr
from protocol import uds
from protocol.frames import Controlword, DriveState, FaultCode, Function, SequencerState
from protocol.image import ControllerImage
from protocol.modes import ControlMode
from protocol.uds import Did, Nrc, SegmentSpec, encode_segments
from tests.firmware_sim.harness import Harness


def test_cia402_state_machine(h: Harness) -> None:
    d = h.drive
    assert d.state == DriveState.SWITCH_ON_DISABLED
    h.setpoint(Controlword.ENABLE_OPERATION)  # not allowed from switch-on disabled
    assert d.state == DriveState.SWITCH_ON_DISABLED
    h.setpoint(Controlword.SHUTDOWN)
    assert d.state == DriveState.READY_TO_SWITCH_ON
    h.setpoint(Controlword.SWITCH_ON)
    assert d.state == DriveState.SWITCHED_ON
    assert fr.ACTUATOR.decode(h.of(Function.ACTUATOR)[-1].data)[2] == 0  # no torque yet
    h.setpoint(Controlword.ENABLE_OPERATION, int(ControlMode.TORQUE), 50_000)
    assert d.state == DriveState.OPERATION_ENABLED
    h.net.run(2)
    torque, _, enabled = fr.ACTUATOR.decode(h.of(Function.ACTUATOR)[-1].data)
    assert enabled == 1 and torque == pytest.approx(50_000, abs=100)
    h.setpoint(Controlword.DISABLE_VOLTAGE)
    assert d.state == DriveState.SWITCH_ON_DISABLED
    h.net.run(1)
    assert fr.ACTUATOR.decode(h.of(Function.ACTUATOR)[-1].data)[:3:2] == (0, 0)
    states = [fr.HEARTBEAT.decode(f.data)[0] for f in h.of(Function.HEARTBEAT)]
    assert {1, 2, 3, 4} <= set(states)  # a heartbeat on every state change


def test_watchdog_faults_on_missing_sync_and_needs_a_reset(h: Harness) -> None:
    d = h.drive
    h.enable(int(ControlMode.TORQUE), 100_000)
    h.net.run(10)
    limit = d.watchdog_ticks
    periods = 0
    while d.state != DriveState.FAULT and periods <= limit + 1:
        h.net.step(sync=False)
        periods += 1
    assert d.state == DriveState.FAULT and periods <= limit + 1
    h.net.step(sync=False)  # the emergency frame is on the bus during the next period
    emcy = [fr.EMERGENCY.decode(f.data) for f in h.of(Function.EMERGENCY)]
    assert emcy and emcy[-1][0] == FaultCode.SYNC_TIMEOUT
    torque, _, enabled = fr.ACTUATOR.decode(h.of(Function.ACTUATOR)[-1].data)
    assert (torque, enabled) == (0, 0)
    h.net.run(20)  # SYNC is back: the drive stays in fault, torque zero
    h.setpoint(Controlword.ENABLE_OPERATION, int(ControlMode.TORQUE), 100_000)
    assert d.state == DriveState.FAULT
    assert all(fr.ACTUATOR.decode(f.data)[2] == 0 for f in h.of(Function.ACTUATOR)[-20:])
    h.setpoint(Controlword.FAULT_RESET)
    assert d.state == DriveState.SWITCH_ON_DISABLED
    log = h.uds(struct.pack(">BH", 0x22, Did.FAULT_LOG))
    assert struct.unpack(">I", log[3:7])[0] == FaultCode.SYNC_TIMEOUT


def test_missing_sensor_frames_fault_too(h: Harness) -> None:
    h.enable()
    h.net.platform.sensor_ids[1] = 0x7FF  # the platform's sensor frames go missing
    h.net.run(h.drive.watchdog_ticks + 2)
    assert h.drive.state == DriveState.FAULT
    assert h.drive.counters.faults[-1][0] == FaultCode.SENSOR_TIMEOUT


def test_sequencer_runs_tick_exactly(h: Harness) -> None:
    s = h.drive.image.header.scalings
    divider = struct.pack(">BHH", 0x2E, uds.Did.TELEMETRY_DIVIDER, 1)  # every tick, as hosts do
    assert h.uds(divider) == b"\x6e" + divider[1:3]
    h.enable()
    speed = s.speed_to_q31(0.01)
    segments = [SegmentSpec(int(ControlMode.SPEED), 300, speed),
                SegmentSpec(int(ControlMode.SPEED), 200, speed, -speed),
                SegmentSpec(int(ControlMode.SPEED), 100, 0)]
    start = h.uds(struct.pack(">BBH", 0x31, 1, uds.Routine.SEQUENCER) + encode_segments(segments))
    assert start[:4] == b"\x71\x01\x02\x00" and start[4] == SequencerState.RUNNING
    h.net.run(650)
    result = h.uds(struct.pack(">BBH", 0x31, 3, uds.Routine.SEQUENCER))
    r = uds.SequencerResults.parse(result[4:])
    assert r.state == SequencerState.DONE and r.ticks_run == 600
    # telemetry A carries the reference: exactly the programme, tick by tick
    first = r.first_tick
    refs = {fr.TELEMETRY_A.decode(f.data)[0]: fr.TELEMETRY_A.decode(f.data)[1]
            for f in h.of(Function.TELEMETRY_A)}
    sc = h.drive.scaling
    expected = ([speed] * 300 + [ramp_value(speed, -speed, k, 200) for k in range(200)]
                + [0] * 100)
    got = [refs[(first + k) & 0xFFFF] for k in range(600)]
    assert got == [sc.q31_to_speed(v) for v in expected]


def test_sequencer_needs_operation_enabled_and_valid_segments(h: Harness) -> None:
    seg = encode_segments([SegmentSpec(int(ControlMode.SPEED), 10, 0)])
    head = struct.pack(">BBH", 0x31, 1, uds.Routine.SEQUENCER)
    assert h.uds(head + seg) == bytes((0x7F, 0x31, Nrc.CONDITIONS_NOT_CORRECT))
    h.enable()
    assert h.uds(head + seg[:-1]) == bytes((0x7F, 0x31, Nrc.INCORRECT_LENGTH))
    bad = encode_segments([SegmentSpec(9, 10, 0)])
    assert h.uds(head + bad) == bytes((0x7F, 0x31, Nrc.REQUEST_OUT_OF_RANGE))
    zero = encode_segments([SegmentSpec(1, 0, 0)])
    assert h.uds(head + zero) == bytes((0x7F, 0x31, Nrc.REQUEST_OUT_OF_RANGE))


def test_read_identity_and_parameters(h: Harness, fcpid_image: ControllerImage) -> None:
    r = h.uds(struct.pack(">BHHH", 0x22, Did.FIRMWARE_VERSION, Did.NODE_ID,
                          Did.ACTIVE_IMAGE_CRC))
    assert r.startswith(b"\x62\xf1\x95fcpid-drive-sim")
    assert r.endswith(struct.pack(">HBHI", Did.NODE_ID, 1, Did.ACTIVE_IMAGE_CRC,
                                  fcpid_image.crc32))
    kp = h.uds(struct.pack(">BH", 0x22, uds.parameter_did("kp_q23")))
    assert struct.unpack(">i", kp[3:])[0] == fcpid_image.coefficients.kp_q23
    fmax = h.uds(struct.pack(">BH", 0x22, uds.parameter_did("ccw.f_max_q15")))
    assert struct.unpack(">i", fmax[3:])[0] == fcpid_image.coefficients.ccw.f_max_q15


def test_writing_parameters_needs_session_security_and_valid_values(h: Harness) -> None:
    did = uds.parameter_did("kp_q23")
    write = struct.pack(">BHi", 0x2E, did, 12345)
    assert h.uds(write) == bytes((0x7F, 0x2E, Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION))
    assert h.uds(b"\x10\x03")[:2] == b"\x50\x03"
    assert h.uds(write) == bytes((0x7F, 0x2E, Nrc.SECURITY_ACCESS_DENIED))
    h.unlock()
    assert h.uds(write) == b"\x6e" + struct.pack(">H", did)
    assert h.drive.controller.image.coefficients.kp_q23 == 12345
    neg = struct.pack(">BHi", 0x2E, uds.parameter_did("torque_limit_q31"), -5)
    assert h.uds(neg) == bytes((0x7F, 0x2E, Nrc.REQUEST_OUT_OF_RANGE))
    h.enable()
    assert h.uds(write) == bytes((0x7F, 0x2E, Nrc.CONDITIONS_NOT_CORRECT))


def test_a_kd_written_to_a_drive_running_the_observer_reaches_its_loop(
        fcpid_image: ControllerImage) -> None:
    """What ``fcpid tune --write`` does to a drive whose image runs the observer: the written
    kd_t takes effect in the observer's loop at the section's share, as read back."""
    from dataclasses import replace

    from protocol.image import FeatureFlag

    image = replace(fcpid_image, coefficients=replace(
        fcpid_image.coefficients, flags=int(FeatureFlag.fcpid_observer())),
        observer=replace(fcpid_image.observer, kd_share_q15=1 << 14), _encoded=b"")
    h = Harness(image)
    assert h.uds(b"\x10\x03")[:2] == b"\x50\x03"
    h.unlock()
    did = uds.parameter_did("kd_t_q23")
    assert h.uds(struct.pack(">BHi", 0x2E, did, 2_000_000)) == b"\x6e" + struct.pack(">H", did)
    assert struct.unpack(">i", h.uds(struct.pack(">BH", 0x22, did))[3:])[0] == 2_000_000
    controller = h.drive.controller
    controller.tick(0, int(ControlMode.SPEED), 0)
    controller.tick(0, int(ControlMode.SPEED), 1 << 24)  # an error step: the derivative's kick
    assert controller.u_d_q31 == (1_000_000 * (1 << 24) + (1 << 22)) >> 23


def test_security_lockout_slows_brute_force(h: Harness) -> None:
    assert h.uds(b"\x27\x01") == bytes((0x7F, 0x27, Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION))
    h.uds(b"\x10\x03")
    codes = []
    for _ in range(4):
        h.uds(b"\x27\x01")
        codes.append(h.uds(b"\x27\x02" + bytes(uds.KEY_SIZE))[2])
    assert codes[:3] == [Nrc.INVALID_KEY, Nrc.INVALID_KEY, Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS]
    assert codes[3] == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED
    assert h.uds(b"\x27\x01")[2] == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED


@pytest.mark.parametrize("request_bytes,nrc", [
    (b"\x99", Nrc.SERVICE_NOT_SUPPORTED),
    (b"\x10", Nrc.INCORRECT_LENGTH),
    (b"\x10\x07", Nrc.SUB_FUNCTION_NOT_SUPPORTED),
    (b"\x22\xfd", Nrc.INCORRECT_LENGTH),
    (b"\x22\x12\x34", Nrc.REQUEST_OUT_OF_RANGE),
    (b"\x3e\x05", Nrc.SUB_FUNCTION_NOT_SUPPORTED),
    (b"\x11\x09", Nrc.SUB_FUNCTION_NOT_SUPPORTED),
    (b"\x31\x01\x99\x99", Nrc.REQUEST_OUT_OF_RANGE),
    (b"\x2e\xfd\x20\x00", Nrc.INCORRECT_LENGTH),
    (b"\x2e\xfd\x20\x00\x00", Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION),  # the watchdog: key-guarded
])
def test_malformed_requests_get_the_right_negative_response(h: Harness, request_bytes: bytes,
                                                            nrc: Nrc) -> None:
    assert h.uds(request_bytes) == bytes((0x7F, request_bytes[0], nrc))


def test_ecu_reset_answers_then_resets(h: Harness) -> None:
    h.enable()
    assert h.uds(b"\x11\x01") == b"\x51\x01"
    assert h.drive.state == DriveState.SWITCH_ON_DISABLED
    assert h.uds(b"\x3e\x80") is None  # suppressed positive response


def test_fuzz_random_frames_never_break_the_tick(h: Harness) -> None:
    """10^5 random frames (random identifiers, lengths 0-8) into the running drive's receive
    path, 40 per period between its ticks (faster than a bus could carry them)."""
    rng = random.Random(7)
    protected = {fr.SYNC_ID, fr.can_id(Function.SENSOR, 1), fr.can_id(Function.SETPOINT, 1)}
    h.enable(int(ControlMode.SPEED), 1_000_000)
    ticks0 = h.drive.counters.ticks
    periods, sent = 2500, 0
    for _ in range(periods):
        for _ in range(40):
            ident = rng.randrange(0x800)
            if ident in protected:  # the loop's own traffic: covered by the tests above
                ident = 0x7FF
            h.drive.on_frame(ident, bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                             h.net.now_ns)
            sent += 1
        h.net.step()
    assert sent == 100_000
    assert h.drive.counters.ticks - ticks0 == periods  # not one tick missed
    assert h.drive.state == DriveState.OPERATION_ENABLED
    counters = uds.FrameCounters.parse(h.uds(struct.pack(">BH", 0x22, Did.FRAME_COUNTERS))[3:])
    assert counters.received > 100_000 and counters.rejected_id > 0
    assert counters.isotp_errors > 0


def test_fuzz_over_the_bus_within_its_capacity(h: Harness) -> None:
    """Random frames through the simulated bus at what it can carry beside the loop."""
    rng = random.Random(8)
    h.enable(int(ControlMode.SPEED), 1_000_000)
    ticks0 = h.drive.counters.ticks
    for _ in range(3000):
        for _ in range(2):
            ident = rng.randrange(0x200, 0x800)  # below the loop's priority, as a tool would
            if ident in (fr.can_id(Function.SETPOINT, 1),):
                continue
            h.net.inject(ident, bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
        h.net.step()
    assert h.drive.counters.ticks - ticks0 == 3000
    assert h.drive.counters.missed_sensor == 0 and h.drive.state == DriveState.OPERATION_ENABLED


def test_fuzz_random_service_requests_get_well_formed_answers(h: Harness) -> None:
    """10^4 random service requests: each answered positively or with a known NRC."""
    rng = random.Random(11)
    supported = {int(s) for s in uds.Service}
    sids = [*sorted(supported), 0x19, 0x85, 0x00, 0xFF]
    known = {int(n) for n in Nrc}
    answered = 0
    for _ in range(10_000):
        sid = rng.choice(sids)
        body = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 12)))
        if sid == 0x11 and body[:1] in (b"\x01", b"\x03", b"\x81", b"\x83"):
            body = b"\x05"  # a real reset would restart the drive mid-test
        response = h.uds(bytes((sid,)) + body, max_ticks=5)
        if response is None:
            continue
        answered += 1
        if response[0] == 0x7F:
            assert response[1] == sid and response[2] in known and len(response) == 3
        else:
            assert response[0] == sid + 0x40
        if sid not in supported:
            assert response == bytes((0x7F, sid, Nrc.SERVICE_NOT_SUPPORTED))
    assert answered > 9_000
    assert h.drive.counters.missed_sensor == 0


def test_the_watchdog_and_the_fault_log_need_the_key(h: Harness) -> None:
    """How long the drive holds its torque without SYNC, and the record of its faults: an
    unlocked tester may change them at rest, no keyless one."""
    watchdog = struct.pack(">BH", 0x2E, Did.WATCHDOG_TICKS)
    clear = b"\x31\x01" + struct.pack(">H", uds.Routine.CLEAR_FAULT_LOG)
    assert h.uds(b"\x10\x03")[0] == 0x50
    assert h.uds(watchdog + struct.pack(">H", 50)) == bytes((0x7F, 0x2E,
                                                             Nrc.SECURITY_ACCESS_DENIED))
    assert h.uds(clear) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    h.unlock()
    assert h.uds(watchdog + struct.pack(">H", 0)) == bytes((0x7F, 0x2E,
                                                            Nrc.REQUEST_OUT_OF_RANGE))
    assert h.uds(watchdog + struct.pack(">H", 50)) == b"\x6e" + watchdog[1:]
    assert h.drive.watchdog_ticks == 50
    assert h.uds(clear) == clear[:1].replace(b"\x31", b"\x71") + clear[1:] + b"\x00"


def test_a_parameter_write_cannot_switch_on_an_observer_the_image_lacks(reference_params
                                                                        ) -> None:
    """The OBSERVER flag written into an image without an observer section would run the PID
    without its integral and with nothing in its place: refused, 0x31."""
    from dataclasses import replace

    from firmware_sim.controller import FcpidController  # noqa: F401 - the tick it would run
    from host.image_builder import build_controller_image
    from protocol.image import FeatureFlag, ObserverCoefficients

    image = build_controller_image(reference_params)
    bare = replace(image, observer=ObserverCoefficients(), _encoded=b"")
    h = Harness(bare)
    h.net.run(5)
    h.unlock()
    did = struct.pack(">H", uds.parameter_did("flags"))
    flags = int(FeatureFlag.fcpid() | FeatureFlag.OBSERVER)
    assert h.uds(b"\x2e" + did + struct.pack(">i", flags)) == \
        bytes((0x7F, 0x2E, Nrc.REQUEST_OUT_OF_RANGE))
    assert not h.drive.image.flags & FeatureFlag.OBSERVER
