"""The socketcand server and the ports' pacing: codecs, bad input, and a host that stalls."""

from __future__ import annotations

import os
import socket
import threading
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim import socketcand_server
from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from firmware_sim.runner import SimRunner
from firmware_sim.simbus import SimFrame
from firmware_sim.socketcand_server import (
    OUTBOUND_QUEUE_FRAMES,
    SOCKET_SEND_BUFFER_BYTES,
    SocketcandServer,
    format_frame,
    parse_commands,
    parse_send,
)
from firmware_sim.transport import PythonCanPort, SlcanPtyPort
from host.client import DriveClient
from protocol import frames as fr
from protocol.image import ControllerImage

identifiers = st.integers(0, 0x7FF)
payloads = st.binary(max_size=8)


@given(identifiers, payloads, st.integers(0, 10**15))
def test_a_served_frame_reads_back_in_python_can(ident: int, data: bytes, ns: int) -> None:
    msg = convert_ascii_message_to_can_message(format_frame(SimFrame(ident, data, "", ns))
                                               .decode())
    assert (msg.arbitration_id, bytes(msg.data)) == (ident, data)
    assert msg.timestamp == pytest.approx(ns / 1e9, abs=1e-6)


@given(identifiers, payloads)
def test_a_python_can_send_parses_to_the_same_frame(ident: int, data: bytes) -> None:
    line = convert_can_message_to_ascii_message(
        can.Message(arbitration_id=ident, data=data, is_extended_id=False))
    commands, rest = parse_commands(line)
    assert rest == "" and [parse_send(c) for c in commands] == [(ident, data)]


@given(st.lists(st.tuples(identifiers, payloads), max_size=20), st.data())
def test_commands_split_anywhere_in_the_stream_parse_the_same(frames, data) -> None:
    stream = "".join(convert_can_message_to_ascii_message(
        can.Message(arbitration_id=i, data=d, is_extended_id=False)) for i, d in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    parsed, buffer, last = [], "", 0
    for cut in [*cuts, len(stream)]:
        commands, buffer = parse_commands(buffer + stream[last:cut])
        parsed += [parse_send(c) for c in commands]
        last = cut
    assert parsed == frames and buffer == ""


@pytest.mark.parametrize("command", [
    "send 123 2 00", "send 123 9 00 01 02 03 04 05 06 07 08", "send 800 0", "send -1 0",
    "send XYZ 1 00", "send 123 1 1FF", "send", "frame 123 0.0 00"])
def test_malformed_send_commands_are_refused(command: str) -> None:
    with pytest.raises(ValueError):
        parse_send(command)


@contextmanager
def _running(port, image: ControllerImage) -> Iterator[tuple[SimRunner, threading.Thread]]:
    """The reference drive (no base motion) served on ``port`` in virtual time, in a thread."""
    runner = SimRunner(Network(reference_platform().with_base("none"), {1: image}), [port])
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        yield runner, thread
    finally:
        runner.request_stop()
        port.close()
        thread.join(5)
        assert not thread.is_alive()


@pytest.fixture()
def served(fcpid_image: ControllerImage) -> Iterator[tuple[SocketcandServer, SimRunner]]:
    """The reference drive behind a socketcand server, in virtual time."""
    server = SocketcandServer("127.0.0.1", 0)
    with _running(server, fcpid_image) as (runner, _thread):
        yield server, runner


def _expect(sock: socket.socket, line: bytes) -> None:
    received = b""
    while len(received) < len(line):
        chunk = sock.recv(len(line) - len(received))
        assert chunk, f"server closed while {line!r} was expected"
        received += chunk
    assert received == line


def _raw_client(server: SocketcandServer, receive_buffer: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if receive_buffer:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
    sock.settimeout(10)
    sock.connect(server.address)
    _expect(sock, b"< hi >")
    return sock


def _served_node_id(server: SocketcandServer) -> int:
    """A host attaching with python-can and reading the drive's node id over its services."""
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=server.address[1],
                  channel="can0")
    try:
        with DriveClient(bus, 1, timeout_s=10) as client:
            return client.identity()["node_id"]
    finally:
        bus.shutdown()


def _read_until_echo(sock: socket.socket) -> None:
    """Read frame lines until the server's ``< echo >`` (which queues behind them)."""
    buffer = ""
    while True:
        chunk = sock.recv(65536)
        assert chunk, "server closed before answering echo"
        commands, buffer = parse_commands(buffer + chunk.decode())
        for command in commands:
            if command == "echo":
                return
            assert command.startswith("frame "), command


def _wait_until_still(runner: SimRunner, seconds: float = 0.5, limit_s: float = 20) -> int:
    """The runner's tick count once it has not moved for ``seconds``."""
    deadline = time.monotonic() + limit_s
    last, since = runner.stats.ticks, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        if runner.stats.ticks != last:
            last, since = runner.stats.ticks, time.monotonic()
        elif last and time.monotonic() - since >= seconds:
            return last
    raise AssertionError(f"the simulation never stopped ({runner.stats.ticks} ticks)")


def test_a_host_that_stops_reading_holds_the_simulation_close_behind(served) -> None:
    """Its backlog is what the bounded queue and the small socket buffers hold, a few hundred
    periods, not the ~15 s of simulated bus the kernel's autotuned buffers kept before; and
    once it reads again every SYNC arrives, none lost."""
    server, runner = served
    sock = _raw_client(server, receive_buffer=4096)
    sock.sendall(b"< open can0 >")
    _expect(sock, b"< ok >")
    sock.sendall(b"< rawmode >")
    _expect(sock, b"< ok >")
    stalled_at = _wait_until_still(runner)
    # every buffer counted at its largest: Linux doubles both socket sizes, the shortest line
    # (a SYNC) is 28 bytes, and every period puts at least 3 frames on this bus (SYNC,
    # sensor, actuator; telemetry every 4th period and heartbeats come on top)
    shortest_line = len(format_frame(SimFrame(fr.SYNC_ID, b"\0\0")))
    kernel_bytes = 2 * SOCKET_SEND_BUFFER_BYTES + 2 * 4096
    bound_ticks = (OUTBOUND_QUEUE_FRAMES + kernel_bytes // shortest_line) // 3 + 10
    assert 0 < stalled_at <= bound_ticks

    ticks: list[int] = []
    buffer = ""
    while len(ticks) < stalled_at + 500:
        commands, buffer = parse_commands(buffer + sock.recv(65536).decode())
        for command in commands:
            parts = command.split()
            if parts[:2] == ["frame", f"{fr.SYNC_ID:03X}"]:
                ticks.append(fr.SYNC.physical(bytes.fromhex(parts[3]))["tick"])
    sock.close()
    assert ticks == [t & 0xFFFF for t in range(ticks[0], ticks[0] + len(ticks))]


def test_a_stalled_host_that_vanishes_releases_the_simulation(served, fcpid_image) -> None:
    """Closed with unread data (the peer sees a reset): the blocked delivery gives up on it and
    the next host is served."""
    server, runner = served
    sock = _raw_client(server, receive_buffer=4096)
    sock.sendall(b"< open can0 >< rawmode >")
    stalled_at = _wait_until_still(runner)
    sock.close()
    assert _served_node_id(server) == 1
    assert runner.stats.ticks > stalled_at
    assert server.counters == {"clients": 2, "malformed_commands": 0,
                               "dropped_frames": 0, "stalled_clients": 0}


def test_a_stop_asked_inside_the_ports_locks_ends_a_stalled_delivery(fcpid_image) -> None:
    """What SIGTERM does to ``fcpid sim``: its handler runs in the main thread between two
    bytecodes, possibly while that thread holds the server's lock or a client queue's. Asking
    to stop must take neither (``fcpid sim`` hung for good when it closed the ports there),
    and must still end a delivery blocked on a host that stopped reading."""
    server = SocketcandServer("127.0.0.1", 0)
    with _running(server, fcpid_image) as (runner, thread):
        sock = _raw_client(server, receive_buffer=4096)
        sock.sendall(b"< open can0 >< rawmode >")
        _wait_until_still(runner)
        client = server.clients[0]

        def stop_holding_the_locks() -> None:
            with server._lock, client.outbound.mutex:
                runner.request_stop()

        asker = threading.Thread(target=stop_holding_the_locks, daemon=True)
        asker.start()
        asker.join(5)
        deadlocked = asker.is_alive()
        if deadlocked:  # a plain Lock may be released by any thread: fail, do not hang
            client.outbound.mutex.release()
            server._lock.release()
        assert not deadlocked, "request_stop waits for a lock its caller holds"
        thread.join(5)
        assert not thread.is_alive(), "the stalled delivery did not end"
        assert not client.closed.is_set()  # only asked to stop: the ports close afterwards
        sock.close()


def test_a_stop_ends_a_delivery_stalled_on_an_slcan_host(fcpid_image) -> None:
    """The host opened the channel and never reads: the pty fills and the simulation waits;
    a stop ends the wait, with the port still open."""
    port = SlcanPtyPort()
    host = os.open(port.path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(host)
    try:
        with _running(port, fcpid_image) as (runner, thread):
            os.write(host, b"O\r")
            stalled_at = _wait_until_still(runner)
            assert stalled_at > 0 and port.attached
            runner.request_stop()
            thread.join(5)
            assert not thread.is_alive(), "the stalled delivery did not end"
            assert runner.stats.ticks == stalled_at + 1  # the period it was delivering
            assert os.read(host, 2) == b"\rt"  # the answer to "O", then the frames held back
    finally:
        os.close(host)


def test_bad_input_gets_errors_and_the_bus_serves_on(served, fcpid_image) -> None:
    server, _runner = served
    sock = _raw_client(server)
    sock.sendall(b"< open can7 >")
    _expect(sock, b"< error could not open bus >")
    sock.sendall(b"< open can0 >")
    _expect(sock, b"< ok >")
    sock.sendall(b"< bcmmode >")
    _expect(sock, b"< error only rawmode is served >")
    sock.sendall(b"< rawmode >")
    _expect(sock, b"< ok >")
    bad = [b"< send 123 9 00 >", b"< send 800 0 >", b"< send XYZ 1 00 >", b"< sen 1 >",
           b"< send 201 1 \xff\xfe >"]
    sock.sendall(b"no brackets at all " + b"".join(bad) + b"< echo >")
    _read_until_echo(sock)  # answered in order: every bad command before it was read
    assert server.clients[0].malformed == len(bad)
    assert server.counters == {"clients": 1, "malformed_commands": len(bad),
                               "dropped_frames": 0, "stalled_clients": 0}
    sock.close()  # a client that stops reading holds the simulation: this one leaves

    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=server.address[1],
                  channel="can0")
    try:
        with DriveClient(bus, 1, timeout_s=10) as client:
            assert client.identity()["image_crc32"] == f"0x{fcpid_image.crc32:08x}"
    finally:
        bus.shutdown()


class _SocketBus(can.BusABC):
    """What vcan0 or can0 look like to the port; ``broken`` makes every send and receive fail
    as a bus-off controller or a vanished interface does."""

    def __init__(self, broken: bool = False) -> None:
        self.broken = broken
        self.channel_info = "socketcan channel 'vcan0'"
        super().__init__(channel="vcan0")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.broken:
            raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout: float | None):
        if self.broken:
            raise can.CanOperationError("Network is down")
        return None, False


def test_a_socket_bus_is_served_in_real_time(fcpid_image: ControllerImage) -> None:
    """Only python-can's in-process virtual bus queues every frame for a slow reader."""
    net = Network(reference_platform().with_base("none"), {1: fcpid_image})
    virtual = can.Bus(interface="virtual", channel="test-transport-pacing")
    try:
        assert not SimRunner(net, [PythonCanPort(virtual)]).wall_clock_paced
        assert SimRunner(net, [PythonCanPort(_SocketBus())]).wall_clock_paced
        assert SimRunner(net, [PythonCanPort(virtual)], realtime=True).wall_clock_paced
    finally:
        virtual.shutdown()


def test_a_failing_bus_is_counted_and_the_simulation_runs_on(fcpid_image) -> None:
    net = Network(reference_platform().with_base("none"), {1: fcpid_image})
    on_the_bus: list[SimFrame] = []
    net.taps.append(on_the_bus.append)
    port = PythonCanPort(_SocketBus(broken=True))
    try:
        stats = SimRunner(net, [port]).run(40)
    finally:
        port.close()
    assert stats.ticks == 40 and net.drives[1].counters.ticks == 40
    assert len(on_the_bus) >= 40 * 3  # SYNC, sensor, actuator every period, and telemetry
    assert port.counters == {"send_errors": len(on_the_bus), "receive_errors": 40,
                             "last_error": "send: Transmit buffer full"}


def _listening_host(server: SocketcandServer, stop: threading.Event) -> threading.Thread:
    """A host that reads everything (as ``fcpid monitor``), so the simulation runs on."""
    sock = _raw_client(server)
    sock.sendall(b"< open can0 >< rawmode >")

    def read() -> None:
        with sock:
            while not stop.is_set():
                try:
                    if not sock.recv(65536):
                        return
                except OSError:
                    return
    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread


def test_a_host_joining_a_running_bus_gets_its_first_answer(served) -> None:
    """With a monitor attached the simulation runs on; a new client's first request, sent as
    soon as python-can is connected, must be answered (its answer was dropped while the
    server still held frames back from the newcomer, and the request timed out)."""
    server, runner = served
    stop = threading.Event()
    monitor = _listening_host(server, stop)
    try:
        _wait_for_ticks(runner, 50)
        for _ in range(3):
            bus = can.Bus(interface="socketcand", host="127.0.0.1", port=server.address[1],
                          channel="can0")
            try:
                with DriveClient(bus, 1, timeout_s=2.0) as client:
                    assert client.read(0xFD00) == b"\x01"  # NODE_ID
            finally:
                bus.shutdown()
    finally:
        stop.set()
        monitor.join(5)


def _wait_for_ticks(runner: SimRunner, ticks: int, limit_s: float = 20) -> None:
    deadline = time.monotonic() + limit_s
    while runner.stats.ticks < ticks:
        assert time.monotonic() < deadline, "the simulation does not run"
        time.sleep(0.01)


def test_a_server_that_goes_away_is_a_lost_bus_not_a_timeout(fcpid_image) -> None:
    """The connection closes under a waiting request (the simulation died): the client says
    the bus is lost instead of waiting out its timeout."""
    import argparse

    from host.bus import open_bus
    from host.client import DriveError

    server = SocketcandServer("127.0.0.1", 0)
    with _running(server, fcpid_image):
        args = argparse.Namespace(interface="socketcand", channel="can0", bitrate=None,
                                  bus_kwargs=["host=127.0.0.1", f"port={server.address[1]}"])
        bus = open_bus(args)
        try:
            with DriveClient(bus, 1, timeout_s=30.0) as client:
                assert client.read(0xFD00) == b"\x01"
                server.close()
                with pytest.raises(DriveError, match="lost the CAN bus: the socketcand server "
                                                     "closed the connection"):
                    client.read(0xFD00)
                with pytest.raises(DriveError, match="lost the CAN bus"):
                    client.setpoint(0)
        finally:
            bus.shutdown()


def _frame_ids(sock: socket.socket, count: int) -> set[int]:
    buffer, ids = "", set()
    while count > 0:
        chunk = sock.recv(65536)
        assert chunk, "server closed"
        commands, buffer = parse_commands(buffer + chunk.decode())
        for command in commands:
            if command.startswith("frame "):
                ids.add(int(command.split()[1], 16))
                count -= 1
    return ids


def test_the_rig_links_are_served_as_channels_of_their_own(reference_params) -> None:
    """Two axes: can0 carries the host bus without the plant's frames; rig2 carries axis 2's
    SYNC, sensor and actuator frames only."""
    from dataclasses import replace

    from host.image_builder import build_controller_image

    images = {n: build_controller_image(replace(reference_params, axis_id=n)) for n in (1, 2)}
    network = Network(reference_platform().with_base("none"), images)
    server = SocketcandServer("127.0.0.1", 0, more_channels=("rig1", "rig2"))
    runner = SimRunner(network, [server, *server.channel_ports])
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    host, link = _raw_client(server), _raw_client(server)
    try:
        host.sendall(b"< open can0 >< rawmode >< echo >")
        link.sendall(b"< open rig2 >< rawmode >< echo >")
        _expect(host, b"< ok >< ok >")
        _expect(link, b"< ok >< ok >")
        on_host, on_link = _frame_ids(host, 400), _frame_ids(link, 400)
    finally:
        runner.request_stop()
        server.close()
        thread.join(5)
    plant = {fr.can_id(f, n) for f in (fr.Function.SENSOR, fr.Function.ACTUATOR) for n in (1, 2)}
    assert fr.SYNC_ID in on_host and fr.can_id(fr.Function.TELEMETRY_A, 2) in on_host
    assert not plant & on_host
    assert on_link == {fr.SYNC_ID, fr.can_id(fr.Function.SENSOR, 2),
                       fr.can_id(fr.Function.ACTUATOR, 2)}
    with pytest.raises(ValueError, match="distinct names"):
        SocketcandServer("127.0.0.1", 0, more_channels=("can0",))


def _stalled_client(server: SocketcandServer) -> socket.socket:
    """A client in rawmode that never reads: its queue and socket buffers fill."""
    sock = _raw_client(server, receive_buffer=4096)
    sock.sendall(b"< open can0 >< rawmode >< echo >")
    return sock


def test_a_client_that_stops_reading_is_disconnected_and_the_others_go_on(
        served, monkeypatch) -> None:
    """Virtual time: the stalled client holds the simulation for STALLED_CLIENT_S at most, then
    is dropped and counted; the drive and another host go on."""
    monkeypatch.setattr(socketcand_server, "STALLED_CLIENT_S", 0.5)
    server, runner = served
    stalled = _stalled_client(server)
    try:
        held_at = _wait_until_still(runner, seconds=0.2)
        deadline = time.monotonic() + 20
        while server.counters["stalled_clients"] == 0:
            assert time.monotonic() < deadline, "the stalled client was never dropped"
            time.sleep(0.05)
        assert _served_node_id(server) == 1
        assert runner.stats.ticks > held_at + 100
        assert server.counters["stalled_clients"] == 1
    finally:
        stalled.close()


def test_in_real_time_a_stalled_client_loses_frames_not_the_drive(fcpid_image,
                                                                   monkeypatch) -> None:
    """Real time: a full client's frames are dropped and counted at once, so the drive keeps
    its period and a second host is served while the first one stalls."""
    monkeypatch.setattr(socketcand_server, "STALLED_CLIENT_S", 30.0)  # keep it attached throughout
    server = SocketcandServer("127.0.0.1", 0)
    runner = SimRunner(Network(reference_platform().with_base("none"), {1: fcpid_image}),
                       [server], realtime=True)
    assert server.drop_when_full
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    stalled = _stalled_client(server)
    try:
        deadline = time.monotonic() + 20
        while server.counters["dropped_frames"] == 0:
            assert time.monotonic() < deadline, "the stalled client's queue never filled"
            time.sleep(0.05)
        before = runner.stats.ticks
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=server.address[1],
                      channel="can0")
        try:
            with DriveClient(bus, 1, timeout_s=5) as client:
                t0 = time.monotonic()
                for _ in range(5):
                    assert client.identity()["node_id"] == 1
                elapsed = time.monotonic() - t0
        finally:
            bus.shutdown()
        assert elapsed < 5
        assert runner.stats.ticks > before  # the period went on while one client stalled
        assert server.counters["stalled_clients"] == 0
    finally:
        stalled.close()
        runner.request_stop()
        server.close()
        thread.join(5)
