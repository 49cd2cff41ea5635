"""The reproducibility machinery: armed sequencer starts, the emulator's rig frames, the
telemetry mask and the base-rate estimate."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.sensing import BaseRateEstimator, counts_to_speed_q24
from protocol import frames as fr
from protocol import uds
from protocol.frames import Function, RigFlag, SequencerState
from protocol.image import ControllerImage
from protocol.modes import ControlMode
from protocol.uds import Did, Nrc, SegmentSpec
from tests.firmware_sim.harness import Harness

ARM = struct.pack(">BBH", 0x31, 1, uds.Routine.SEQUENCER_AT)
RESULTS = struct.pack(">BBH", 0x31, 3, uds.Routine.SEQUENCER)


def _sync_tick(h: Harness) -> int:
    return h.net.platform.tick - 1  # the counter of the latest SYNC


def test_armed_sequence_starts_on_its_sync_from_a_cleared_loop(h: Harness) -> None:
    h.enable(int(ControlMode.SPEED), 10_000)  # some loop state to clear
    h.net.run(50)
    at = _sync_tick(h) + 300
    segments = [SegmentSpec(int(ControlMode.SPEED), 100, 0)]
    answer = h.uds(ARM + struct.pack(">H", at) + uds.encode_segments(segments))
    assert answer[:4] == b"\x71\x01\x02\x02" and answer[4] == SequencerState.ARMED
    while _sync_tick(h) < at:
        assert h.drive.sequencer.state == SequencerState.ARMED
        wound_up = h.drive.controller.integ_q47
        h.net.step()
    assert h.drive.sequencer.state == SequencerState.RUNNING
    assert h.drive.sequencer.ticks_run == 1
    # one tick from a cleared integrator, not the wound-up one of the manual reference
    assert wound_up != 0 and abs(h.drive.controller.integ_q47) < abs(wound_up) / 10
    h.net.run(120)
    r = uds.SequencerResults.parse(h.uds(RESULTS)[4:])
    assert r.state == SequencerState.DONE and r.ticks_run == 100
    # the drive's tick counter of that SYNC is first_tick: telemetry proves it
    beats = [fr.HEARTBEAT.decode(f.data) for f in h.of(Function.HEARTBEAT)]
    assert any(b[2] == SequencerState.RUNNING for b in beats)  # reported at once


def test_arming_for_a_past_or_far_sync_is_refused(h: Harness) -> None:
    h.enable()
    seg = uds.encode_segments([SegmentSpec(int(ControlMode.SPEED), 10, 0)])
    now = _sync_tick(h)
    for at in (now, now - 5, now + uds.ARM_HORIZON_TICKS + 100):
        assert h.uds(ARM + struct.pack(">H", at & 0xFFFF) + seg) == bytes(
            (0x7F, 0x31, Nrc.REQUEST_OUT_OF_RANGE))
    assert h.uds(ARM + b"\x00") == bytes((0x7F, 0x31, Nrc.INCORRECT_LENGTH))
    h.setpoint(0)  # disabled: refused, as the immediate start
    assert h.uds(ARM + struct.pack(">H", (now + 500) & 0xFFFF) + seg) == bytes(
        (0x7F, 0x31, Nrc.CONDITIONS_NOT_CORRECT))


def test_telemetry_mask_selects_frames_and_rejects_bad_values(h: Harness) -> None:
    write = struct.pack(">BH", 0x2E, Did.TELEMETRY_FRAMES)
    assert h.uds(write + b"\x03") == b"\x6e" + struct.pack(">H", Did.TELEMETRY_FRAMES)
    assert h.uds(struct.pack(">BH", 0x22, Did.TELEMETRY_FRAMES))[3:] == b"\x03"
    h.frames.clear()
    h.net.run(20)
    assert len(h.of(Function.TELEMETRY_A)) == 20 and len(h.of(Function.TELEMETRY_B)) == 20
    assert not h.of(Function.TELEMETRY_C) and not h.of(Function.TELEMETRY_D)
    assert h.uds(write + b"\x10") == bytes((0x7F, 0x2E, Nrc.REQUEST_OUT_OF_RANGE))
    assert h.uds(write + b"\x03\x00") == bytes((0x7F, 0x2E, Nrc.INCORRECT_LENGTH))


def _rig(h: Harness, at: int, flags: int, seed: int = 5, scale: int = 10_000) -> None:
    h.net.inject(fr.can_id(Function.RIG_CONTROL, h.node),
                 fr.RIG_CONTROL.encode(at & 0xFFFF, seed, scale, flags, 0))


def test_rig_restart_and_truth_frames(h: Harness) -> None:
    h.enable(int(ControlMode.TORQUE), 500_000)  # push the axis away from where it started
    h.net.run(300)
    plant = h.net.platform.axes[1]
    assert abs(plant.inertial_angle) > 1e-4
    at = _sync_tick(h) + 10
    _rig(h, at, int(RigFlag.RESTART | RigFlag.TRUTH))
    h.frames.clear()
    h.net.run(20)
    truth = [fr.RIG_TRUTH.decode(f.data) for f in h.of(Function.RIG_TRUTH)]
    ticks = [t[0] for t in truth]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))) and len(ticks) >= 17
    restarted = next(t for t in truth if t[0] == at & 0xFFFF)
    assert restarted[1] == 0  # the axis starts over at rest, angle 0
    # truth follows the axis' actuator frame in the bus order, never before it
    order = [f.arbitration_id for f in h.frames]
    act, tru = fr.can_id(Function.ACTUATOR, 1), fr.can_id(Function.RIG_TRUTH, 1)
    first_truth = order.index(tru)
    assert act in order[:first_truth]
    _rig(h, _sync_tick(h) + 50, int(RigFlag.RESTART))
    assert h.net.step() is None and h.net.platform.pending_restart
    _rig(h, 0, 0)  # truth off, and the pending restart cancelled
    h.net.run(2)
    h.frames.clear()
    h.net.run(5)
    assert not h.of(Function.RIG_TRUTH) and not h.net.platform.pending_restart


def test_an_oracle_restart_feeds_the_plants_friction_back(h: Harness) -> None:
    h.enable(int(ControlMode.TORQUE), 200_000)  # 0.2 N·m: loads the bristles, below breakaway
    at = _sync_tick(h) + 5
    _rig(h, at, int(RigFlag.RESTART | RigFlag.ORACLE))
    h.net.run(40)
    plant = h.net.platform.axes[1]
    assert plant.oracle and plant.period_friction_nm > 0.05
    # the amplifier gets the drive's command plus the friction of the previous period
    assert plant.torque_cmd_nm == pytest.approx(0.2 + plant.period_friction_nm, abs=3e-3)
    _rig(h, _sync_tick(h) + 5, int(RigFlag.RESTART))
    h.net.run(10)
    plant = h.net.platform.axes[1]
    assert not plant.oracle and plant.torque_cmd_nm == pytest.approx(0.2, abs=3e-4)


def test_telemetry_d_carries_the_encoder_the_tick_used(h: Harness) -> None:
    h.enable(int(ControlMode.TORQUE), 800_000)  # beyond breakaway: the shaft turns
    h.frames.clear()
    h.net.run(200)
    d = [fr.TELEMETRY_D.decode(f.data) for f in h.of(Function.TELEMETRY_D)]
    sensors = [fr.SENSOR.decode(f.data) for f in h.of(Function.SENSOR)]
    assert len(d) >= 190 and d[-1][4] != d[0][4]
    assert {row[4] for row in d} <= {s[1] for s in sensors}  # the sensor frames' readings
    answer = h.uds(struct.pack(">BH", 0x22, Did.ENCODER_RESOLUTION))
    assert answer[:3] == b"\x62" + struct.pack(">H", Did.ENCODER_RESOLUTION)
    assert int.from_bytes(answer[3:], "big") == h.drive.config.encoder_counts_per_rev


def test_malformed_rig_frames_are_counted_not_fatal(h: Harness) -> None:
    platform = h.net.platform
    ident = fr.can_id(Function.RIG_CONTROL, 1)
    h.net.inject(ident, b"\x01\x02")  # short
    _rig(h, 5, 0x80)  # unknown flag
    _rig(h, 5, int(RigFlag.RESTART), scale=0)  # a zero friction scale
    h.net.run(3)
    assert platform.rejected == 3 and not platform.pending_restart
    assert h.drive.counters.ticks > 0


def test_same_rig_restart_and_armed_start_give_identical_runs(
        fcpid_image: ControllerImage) -> None:
    """Two networks with different histories, restarted and armed for different ticks:
    the runs after the restart are identical to the bit."""
    runs = []
    for idle in (40, 137):
        h = Harness(fcpid_image)  # a fresh network each time, with its own history
        # as experiments run: telemetry A and B beside the truth frame (SPEC, bus load)
        assert h.uds(struct.pack(">BH", 0x2E, Did.TELEMETRY_FRAMES) + b"\x03")[0] == 0x6E
        h.enable(int(ControlMode.SPEED), 20_000)
        h.net.run(idle)
        at = _sync_tick(h) + 250
        _rig(h, at, int(RigFlag.RESTART | RigFlag.TRUTH), seed=9)
        speed = fcpid_image.header.scalings.speed_to_q31(math.radians(0.2))
        seg = [SegmentSpec(int(ControlMode.SPEED), 180, speed),
               SegmentSpec(int(ControlMode.SPEED), 180, -speed)]
        assert h.uds(ARM + struct.pack(">H", at & 0xFFFF) + uds.encode_segments(seg))[4] \
            == SequencerState.ARMED
        h.frames.clear()
        h.net.run(at - _sync_tick(h) + 360)
        truth = {t[0]: t[1] for t in (fr.RIG_TRUTH.decode(f.data)
                                      for f in h.of(Function.RIG_TRUTH))}
        runs.append([truth[(at + k) & 0xFFFF] for k in range(360)])
    assert runs[0] == runs[1] and len(set(runs[0])) > 100


@given(st.integers(0, 0xFFFF), st.integers(-3000, 3000))
def test_base_rate_estimate_unwraps_the_16_bit_encoder(start: int, counts_per_tick: int) -> None:
    image_header = _header()
    est = BaseRateEstimator(1 << 20, image_header)
    k = counts_to_speed_q24(1 << 20, image_header)
    relative_q31 = (counts_per_tick * k + (1 << 23)) >> 24
    gyro = relative_q31  # the axis turns with the encoder: the base is still
    for n in range(40):
        base = est.update(gyro, (start + n * counts_per_tick) & 0xFFFF)
    assert base == 0


def test_base_rate_estimate_follows_a_moving_base() -> None:
    header = _header()
    est = BaseRateEstimator(1 << 20, header)
    s = header.scalings
    base_q31 = s.speed_to_q31(0.5)  # the payload is still, the base turns at 0.5 rad/s
    counts_per_tick = -0.5 * s.period_s / (2 * math.pi) * (1 << 20)
    out = [est.update(0, math.floor(n * counts_per_tick) & 0xFFFF) for n in range(60)]
    assert out[0] == 0  # no previous count after a reset
    assert abs(out[-1] - base_q31) < 0.01 * base_q31
    est.reset()
    assert est.update(0, 1234) == 0


def _header():
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params

    return build_controller_image(load_params(REFERENCE_PARAMS)).header
