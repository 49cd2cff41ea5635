"""The reproducibility machinery: armed sequencer starts, the emulator's rig frames, the
telemetry mask and the base-rate estimate."""

from __future__ import annotations

import math
import struct
from dataclasses import replace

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
    assert h.uds(write + b"\x0c") == b"\x6e" + struct.pack(">H", Did.TELEMETRY_FRAMES)
    assert h.uds(struct.pack(">BH", 0x22, Did.TELEMETRY_FRAMES))[3:] == b"\x0c"
    h.frames.clear()
    h.net.run(20)
    assert len(h.of(Function.TELEMETRY_C)) == 5 and len(h.of(Function.TELEMETRY_D)) == 5
    assert not h.of(Function.TELEMETRY_A) and not h.of(Function.TELEMETRY_B)
    assert h.uds(write + b"\x10") == bytes((0x7F, 0x2E, Nrc.REQUEST_OUT_OF_RANGE))
    assert h.uds(write + b"\x03\x00") == bytes((0x7F, 0x2E, Nrc.INCORRECT_LENGTH))


def test_telemetry_runs_at_its_divider_on_the_nodes_phase_and_says_so(h: Harness) -> None:
    """By default A and B every 4th SYNC at the node's phase; a new schedule is announced by a
    heartbeat before the first frame at it, so a listener knows the stride."""
    h.frames.clear()
    h.net.run(40)
    sync = {f.timestamp_ns // h.net.period_ns: fr.SYNC.decode(f.data)[0]
            for f in h.frames if f.arbitration_id == fr.SYNC_ID}
    sent = [sync[f.timestamp_ns // h.net.period_ns] for f in h.of(Function.TELEMETRY_A)]
    assert len(sent) == 10 and all(fr.telemetry_due(t, h.node, 4) for t in sent)
    assert len(h.of(Function.TELEMETRY_B)) == 10 and not h.of(Function.TELEMETRY_C)
    h.frames.clear()
    write = struct.pack(">BHH", 0x2E, Did.TELEMETRY_DIVIDER, 1)
    assert h.uds(write) == b"\x6e" + write[1:3]
    first_a = next(i for i, f in enumerate(h.frames)
                   if f.arbitration_id == fr.can_id(Function.TELEMETRY_A, h.node))
    beats = [i for i, f in enumerate(h.frames[:first_a])
             if f.arbitration_id == fr.can_id(Function.HEARTBEAT, h.node)]
    assert beats and fr.HEARTBEAT.parse(h.frames[beats[-1]].data)["telemetry_divider"] == 1
    h.frames.clear()
    h.net.run(20)
    assert len(h.of(Function.TELEMETRY_A)) == 20
    ticks = [fr.TELEMETRY_A.decode(f.data)[0] for f in h.of(Function.TELEMETRY_A)]
    assert ticks == list(range(ticks[0], ticks[0] + 20))


def test_three_axes_take_turns_on_the_bus() -> None:
    from firmware_sim.netsim import Network
    from firmware_sim.platform.config import reference_platform
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params

    params = load_params(REFERENCE_PARAMS)
    images = {n: build_controller_image(replace(params, axis_id=n)) for n in (1, 2, 3)}
    net = Network(reference_platform().with_base("none"), images)
    frames: list = []
    net.taps.append(frames.append)
    net.run(40)
    periods: dict[int, set[int]] = {}
    for f in frames:
        spec = fr.frame_for_id(f.arbitration_id)
        if spec is not None and spec[0] is fr.TELEMETRY_A:
            periods.setdefault(f.timestamp_ns // net.period_ns, set()).add(spec[1])
    assert all(len(nodes) == 1 for nodes in periods.values())  # one axis per period
    assert sorted(len([p for p, n in periods.items() if node in n]) for node in (1, 2, 3)) \
        == [10, 10, 10]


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
    assert h.uds(struct.pack(">BH", 0x2E, Did.TELEMETRY_DIVIDER) + b"\x00\x01")[0] == 0x6E
    assert h.uds(struct.pack(">BH", 0x2E, Did.TELEMETRY_FRAMES) + b"\x0f")[0] == 0x6E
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


def _enabled(net, node: int, speed: int) -> None:
    """Walk drive ``node`` to operation enabled in speed mode. Each setpoint goes on the bus
    0.6 ms into a period, after the loop's frames: on one shared bus a host frame at the
    period's start delays that period's SYNC, which no test of the loop wants."""
    for cw, _ in fr.ENABLE_SEQUENCE:
        data = fr.SETPOINT.encode(int(cw), int(ControlMode.SPEED), 0, speed)
        net.bus.schedule(net.ticks * net.period_ns + 600_000, lambda d=data: net.inject(
            fr.can_id(Function.SETPOINT, node), d))
        net.run(3)


def test_with_rig_links_an_axis_runs_as_it_does_alone() -> None:
    """Three axes: each axis's sensor and actuator frames leave the host bus for a link of
    its own, and axis 1's loop (the torque it commands, the speed it measures) is the one it
    has when alone on one bus, to the last bit."""
    from firmware_sim.netsim import Network, rig_channel
    from firmware_sim.platform.config import reference_platform
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params

    params = load_params(REFERENCE_PARAMS)
    images = {n: build_controller_image(replace(params, axis_id=n)) for n in (1, 2, 3)}
    alone = Network(reference_platform().with_base("none"), {1: images[1]})
    three = Network(reference_platform().with_base("none"), images)
    assert set(three.channels) == {"host", "rig1", "rig2", "rig3"} and len(alone.channels) == 1
    host_frames: list = []
    link_frames: list = []
    three.taps.append(host_frames.append)
    three.channels[rig_channel(2)].taps.append(link_frames.append)
    commanded: dict[str, list[bytes]] = {"alone": [], "three": []}
    actuator = fr.can_id(Function.ACTUATOR, 1)

    def recorder(out: list[bytes]):
        return lambda f: out.append(f.data) if f.arbitration_id == actuator else None

    for name, net in (("alone", alone), ("three", three)):
        _enabled(net, 1, 2_000_000)  # 0.02 rad/s
        net.channels["host" if name == "alone" else "rig1"].taps.append(
            recorder(commanded[name]))
        net.run(300)
    assert commanded["alone"] == commanded["three"] and len(commanded["alone"]) == 300
    assert alone.platform.axes[1].w_m == three.platform.axes[1].w_m != 0
    plant_ids = {fr.can_id(f, n) for f in (Function.SENSOR, Function.ACTUATOR) for n in (1, 2, 3)}
    assert not plant_ids & {f.arbitration_id for f in host_frames}
    assert {f.arbitration_id for f in link_frames} == {
        fr.SYNC_ID, fr.can_id(Function.SENSOR, 2), fr.can_id(Function.ACTUATOR, 2)}
    loads = three.load()
    assert loads["host"]["mean"] < 0.7 and loads["rig2"]["mean"] == pytest.approx(0.325, abs=1e-3)


def test_the_programming_session_pauses_telemetry_and_says_so(h: Harness) -> None:
    h.frames.clear()
    assert h.uds(b"\x10\x02")[0] == 0x50  # programming session
    h.net.run(20)
    beats = [fr.HEARTBEAT.parse(f.data) for f in h.of(Function.HEARTBEAT)]
    assert beats and beats[0]["telemetry_divider"] == 0
    sent_after = [f for f in h.of(Function.TELEMETRY_A)
                  if f.timestamp_ns > h.of(Function.HEARTBEAT)[0].timestamp_ns]
    assert not sent_after
    assert h.uds(b"\x10\x01")[0] == 0x50  # back to default: announced, and telemetry again
    assert fr.HEARTBEAT.parse(h.of(Function.HEARTBEAT)[-1].data)["telemetry_divider"] == 4
    h.net.run(8)
    assert h.of(Function.TELEMETRY_A)
