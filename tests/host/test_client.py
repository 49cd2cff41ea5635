"""The service client against a hand-driven drive: transport timeouts follow the caller's."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import pytest

from host.client import DriveClient, DriveError
from protocol import frames as fr
from protocol.frames import Function

DID = 0xF190
VALUE = bytes(range(20))
CF_PAUSE_S = 1.5
"""Pause of the slow drive between its first frame and the consecutive frames: longer than
ISO 15765-2's 1 s N_Cr, which a client that allows more must not apply."""


def _slow_drive(channel: str, stop: threading.Event) -> None:
    """Answers one ReadDataByIdentifier as a multi-frame response, pausing before the CFs."""
    request_id = fr.can_id(Function.SERVICE_REQUEST, 1)
    response_id = fr.can_id(Function.SERVICE_RESPONSE, 1)
    payload = bytes([0x62, DID >> 8, DID & 0xFF]) + VALUE
    with can.Bus(interface="virtual", channel=channel) as bus:
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id != request_id or msg.data[1] != 0x22:
                continue
            bus.send(can.Message(arbitration_id=response_id, is_extended_id=False,
                                 data=bytes([0x10, len(payload)]) + payload[:6]))
            while not stop.is_set():  # the client's flow control
                fc = bus.recv(0.05)
                if fc is not None and fc.arbitration_id == request_id and fc.data[0] == 0x30:
                    break
            time.sleep(CF_PAUSE_S)
            rest = payload[6:]
            for seq, start in enumerate(range(0, len(rest), 7), start=1):
                chunk = rest[start:start + 7]
                bus.send(can.Message(arbitration_id=response_id, is_extended_id=False,
                                     data=bytes([0x20 | seq & 0xF]) + chunk
                                     + b"\xcc" * (7 - len(chunk))))


@pytest.fixture()
def slow_drive_bus(request: pytest.FixtureRequest) -> Iterator[can.BusABC]:
    channel = f"fcpid-test-client-{request.node.name}"
    stop = threading.Event()
    with can.Bus(interface="virtual", channel=channel) as host_bus:
        thread = threading.Thread(target=_slow_drive, args=(channel, stop), daemon=True)
        thread.start()
        time.sleep(0.05)  # the drive's end of the channel exists before the request
        try:
            yield host_bus
        finally:
            stop.set()
            thread.join(5)


def test_a_patient_client_waits_past_the_iso_tp_default(slow_drive_bus: can.BusABC) -> None:
    with DriveClient(slow_drive_bus, 1, timeout_s=4.0) as client:
        assert client.read(DID) == VALUE


def test_a_client_at_the_standard_timeout_gives_up_with_a_clear_error(
        slow_drive_bus: can.BusABC) -> None:
    with DriveClient(slow_drive_bus, 1, timeout_s=1.0) as client, \
            pytest.raises(DriveError, match="did not answer"):
        client.read(DID)


def _telemetry(tick: int) -> can.Message:
    return can.Message(arbitration_id=fr.can_id(Function.TELEMETRY_A, 1), is_extended_id=False,
                       data=fr.TELEMETRY_A.encode(tick & 0xFFFF, 0, 0))


def _heartbeat(divider: int) -> can.Message:
    return can.Message(arbitration_id=fr.can_id(Function.HEARTBEAT, 1), is_extended_id=False,
                       data=fr.HEARTBEAT.encode(1, 0, 0, 0, divider, 0x03))


def test_lost_samples_are_counted_at_the_announced_stride() -> None:
    """Telemetry every 4th tick is no loss; the stride comes from the heartbeat, also for
    samples that came before it; a change of stride loses nothing."""
    from host.cyclic import CyclicReader

    reader = CyclicReader(1)
    for tick in (65530, 65534, 2, 10):  # across the 16-bit wrap; 6 is missing
        reader.on_message_received(_telemetry(tick))
    assert reader.lost_ticks == 0 and reader.telemetry_stride is None  # not known yet
    reader.on_message_received(_heartbeat(4))
    assert reader.lost_ticks == 1
    reader.on_message_received(_heartbeat(1))  # the runner asks for every tick
    for tick in (11, 12, 13, 15):  # 14 is missing
        reader.on_message_received(_telemetry(tick))
    reader.on_message_received(_heartbeat(4))
    for tick in (16, 20, 24):  # back to every 4th: the first step is a phase change
        reader.on_message_received(_telemetry(tick))
    assert reader.lost_ticks == 2 and reader.telemetry_ticks == 11
    assert reader.span_ticks == 24 + 65536 - 65530 + 1


def test_a_pause_the_drive_announces_is_no_loss() -> None:
    """The programming session holds telemetry back (its heartbeat says divider 0): the gap
    until telemetry resumes is not counted as lost."""
    from host.cyclic import CyclicReader

    reader = CyclicReader(1)
    reader.on_message_received(_heartbeat(4))
    for tick in (100, 104):
        reader.on_message_received(_telemetry(tick))
    reader.on_message_received(_heartbeat(0))  # programming session
    reader.on_message_received(_heartbeat(4))  # the rebooted drive
    for tick in (5000, 5004, 5012):  # 5008 is missing
        reader.on_message_received(_telemetry(tick))
    assert reader.lost_ticks == 1


def _deaf_once_drive(channel: str, stop: threading.Event, ignored: list[int]) -> None:
    """Answers ReadDataByIdentifier (single frame), but lets the very first request go."""
    request_id = fr.can_id(Function.SERVICE_REQUEST, 1)
    response_id = fr.can_id(Function.SERVICE_RESPONSE, 1)
    payload = bytes([0x62, DID >> 8, DID & 0xFF, 0x2A])
    with can.Bus(interface="virtual", channel=channel) as bus:
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id != request_id or msg.data[1] != 0x22:
                continue
            if not ignored:
                ignored.append(1)
                continue
            bus.send(can.Message(arbitration_id=response_id, is_extended_id=False,
                                 data=bytes([len(payload)]) + payload))


def test_the_first_request_is_tried_again_but_later_ones_are_not() -> None:
    """A drive (or bus) that has just started may miss the first request: the client asks
    once more before it reports no answer; a later unanswered request fails at once."""
    channel = "fcpid-test-client-deaf-once"
    stop, ignored = threading.Event(), []
    with can.Bus(interface="virtual", channel=channel) as host_bus:
        thread = threading.Thread(target=_deaf_once_drive, args=(channel, stop, ignored),
                                  daemon=True)
        thread.start()
        time.sleep(0.05)
        try:
            with DriveClient(host_bus, 1, timeout_s=0.3) as client:
                assert client.read(DID) == b"\x2a" and ignored == [1]
                assert len(client.service_latencies_s) == 1
                ignored.clear()  # the drive misses one request again: no second chance
                with pytest.raises(DriveError, match="did not answer"):
                    client.read(DID)
        finally:
            stop.set()
            thread.join(5)
