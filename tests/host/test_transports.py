"""The drive reached through python-can transports: SLCAN on a pty, SocketCAN (vcan0)."""

from __future__ import annotations

import errno
import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest

from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from firmware_sim.runner import SimRunner
from firmware_sim.transport import PythonCanPort, SlcanPtyPort
from host.client import DriveClient
from protocol.image import ControllerImage


def _socketcan_reason() -> str | None:
    """Why SocketCAN tests cannot run here (None: they can)."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return "the kernel has no SocketCAN (AF_CAN: errno 97, address family not supported)"
        return f"cannot open an AF_CAN socket: {exc}"
    try:
        s.bind(("vcan0",))
    except OSError as exc:
        return f"no vcan0 interface ({exc.strerror}); load vcan and create vcan0"
    finally:
        s.close()
    return None


def _run_sim(image: ControllerImage, port) -> Iterator[SimRunner]:
    net = Network(reference_platform().with_base("none"), {1: image})
    runner = SimRunner(net, [port])
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        yield runner
    finally:
        runner.request_stop()  # ends a delivery waiting on a reader that has gone
        port.close()
        thread.join(5)
        assert not thread.is_alive()


@pytest.fixture()
def slcan_sim(fcpid_image: ControllerImage) -> Iterator[SlcanPtyPort]:
    port = SlcanPtyPort()
    yield from (port for _ in _run_sim(fcpid_image, port))


def test_serial_link_over_a_pty(slcan_sim: SlcanPtyPort, fcpid_image: ControllerImage) -> None:
    bus = can.Bus(interface="slcan", channel=slcan_sim.path, bitrate=1_000_000)
    try:
        with DriveClient(bus, 1) as client:
            assert client.identity()["image_crc32"] == f"0x{fcpid_image.crc32:08x}"
            client.enable()
            start = client.reader.telemetry_ticks
            deadline = time.monotonic() + 20
            while client.reader.telemetry_ticks - start < 500:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            assert client.reader.lost_ticks == 0
            client.disable()
    finally:
        bus.shutdown()
    assert slcan_sim.malformed == 0


REASON = _socketcan_reason()


@pytest.mark.skipif(REASON is not None, reason=REASON or "")
def test_socketcan_vcan0(fcpid_image: ControllerImage) -> None:
    sim_bus = can.Bus(interface="socketcan", channel="vcan0")
    port = PythonCanPort(sim_bus)
    for _ in _run_sim(fcpid_image, port):
        host = can.Bus(interface="socketcan", channel="vcan0")
        try:
            with DriveClient(host, 1) as client:
                assert client.identity()["node_id"] == 1
                client.enable()
                time.sleep(1.0)
                assert client.reader.telemetry_ticks > 100 and client.reader.lost_ticks == 0
                client.disable()
        finally:
            host.shutdown()
