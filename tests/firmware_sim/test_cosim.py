"""Co-simulation timing and the virtual-time CAN bus."""

from __future__ import annotations

import math

import pytest

from firmware_sim.cosim import CoSimulation, Timing, constant_reference
from firmware_sim.platform.config import platform_from_mapping, reference_platform
from firmware_sim.simbus import SimBus, SimFrame
from protocol.canbits import frame_bits, worst_case_frame_bits
from protocol.image import ControllerImage
from protocol.modes import ControlMode


def test_timing_follows_the_bus_and_compute_slot() -> None:
    t = Timing.for_platform(reference_platform(), 1e-3)
    assert t.sensor_frame_s == pytest.approx(135e-6)
    assert t.actuation_delay_s == pytest.approx(2 * 135e-6 + 100e-6)
    slow = platform_from_mapping({"timing": {"bitrate": 125_000}})
    with pytest.raises(ValueError, match="do not fit"):
        Timing.for_platform(slow, 1e-3)


def test_command_takes_effect_after_the_actuation_delay(fcpid_image: ControllerImage) -> None:
    sim = CoSimulation(fcpid_image, reference_platform().with_base("none"))
    sim.run(5, constant_reference(ControlMode.DISABLED))
    assert sim.plant.torque_cmd_nm == 0.0
    sim.run(1, constant_reference(ControlMode.TORQUE, 1000))
    # the plant is now at the end of the period: the command was applied after the delay
    assert sim.plant.torque_cmd_nm == pytest.approx(
        1000 * fcpid_image.header.scalings.torque_fs_nm / 32768, abs=2.5e-4)
    assert sim.plant.t == pytest.approx(6e-3)
    assert sim.tick_count == 6


def test_realtime_mode_paces_by_the_wall_clock(fcpid_image: ControllerImage) -> None:
    sim = CoSimulation(fcpid_image, reference_platform(), realtime=True)
    trace = sim.run(60, constant_reference(ControlMode.SPEED), record=False)
    assert trace.wall_s >= 0.059
    assert 0 <= trace.missed_deadlines <= 60


class Recorder:
    def __init__(self, name: str) -> None:
        self.name = name
        self.frames: list[tuple[SimFrame, int]] = []

    def on_frame(self, frame: SimFrame, now_ns: int) -> None:
        self.frames.append((frame, now_ns))


@pytest.mark.parametrize("exact", [False, True])
def test_bus_arbitrates_by_identifier_and_times_frames(exact: bool) -> None:
    bus = SimBus(1_000_000, exact_stuffing=exact)
    a, b = Recorder("a"), Recorder("b")
    bus.attach(a)
    bus.attach(b)
    bus.send("a", 0x300, bytes(8))
    bus.send("a", 0x080, bytes(8))
    bus.send("a", 0x181, b"\x01\x02")
    bus.run_until(10_000_000)
    ids = [f.arbitration_id for f, _ in b.frames]
    assert ids == [0x080, 0x181, 0x300]
    assert a.frames == []  # no echo to the sender
    bits = frame_bits if exact else (lambda ident, data: worst_case_frame_bits(len(data)))
    t1 = bits(0x080, bytes(8)) * 1000
    t2 = t1 + bits(0x181, b"\x01\x02") * 1000
    assert [now for _, now in b.frames][:2] == [t1, t2]
    assert all(f.timestamp_ns == now for f, now in b.frames)
    assert bus.stats.frames == 3 and bus.load == pytest.approx(bus.stats.busy_ns / 10_000_000)


def test_acceptance_filters_route_frames_in_attach_order() -> None:
    """A filtered node gets only its identifiers, an unfiltered one everything but its own
    frames; a node attached later is routed from then on."""
    bus = SimBus()
    log: list[tuple[str, int]] = []

    class Node:
        def __init__(self, name: str, accepts: frozenset[int] | None) -> None:
            self.name, self.accepts = name, accepts

        def on_frame(self, frame: SimFrame, now_ns: int) -> None:
            log.append((self.name, frame.arbitration_id))

    bus.attach(Node("all", None))
    bus.attach(Node("some", frozenset({0x100})))
    for ident in (0x100, 0x200):
        bus.send("all", ident, b"")
        bus.send("other", ident, b"")
    bus.run_until(1_000_000)
    assert log == [("some", 0x100), ("all", 0x100), ("some", 0x100), ("all", 0x200)]
    log.clear()
    bus.attach(Node("late", frozenset({0x200})))
    bus.send("other", 0x200, b"")
    bus.run_until(2_000_000)
    assert log == [("all", 0x200), ("late", 0x200)]


def test_frames_queued_while_busy_wait_and_events_interleave() -> None:
    bus = SimBus(500_000, exact_stuffing=True)
    r = Recorder("r")
    bus.attach(r)
    log: list[str] = []
    bus.schedule(100_000, lambda: (log.append("tick"), bus.send("x", 0x10, b"")))
    bus.send("x", 0x700, bytes(8))
    bus.run_until(2_000_000)
    first_end = frame_bits(0x700, bytes(8)) * 2000
    assert [f.arbitration_id for f, _ in r.frames] == [0x700, 0x10]
    assert r.frames[1][1] == first_end + frame_bits(0x10, b"") * 2000
    assert log == ["tick"]


@pytest.mark.parametrize("bad", [(0x800, b""), (0x10, bytes(9))])
def test_invalid_frames_are_refused(bad: tuple[int, bytes]) -> None:
    with pytest.raises(ValueError):
        SimBus().send("x", *bad)


def test_frame_lengths() -> None:
    assert worst_case_frame_bits(8) == 135
    for ident in range(0, 0x800, 97):
        for data in (b"", bytes(8), b"\xff" * 8, bytes(range(8))):
            bits = frame_bits(ident, data)
            assert 47 + 8 * len(data) <= bits <= worst_case_frame_bits(len(data))
    assert math.isclose(frame_bits(0x181, bytes([0x55] * 8)), 111 + 0, abs_tol=4)
