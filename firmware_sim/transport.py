"""Edges between the simulated network and the outside: socketcand server, python-can bus.

Each port gives the simulation the frames it received (:meth:`drain`) and takes the frames the
simulation put on the bus (:meth:`deliver`). The socketcand and SLCAN ports never drop frames: a
slow receiver blocks the simulation (TCP or pty backpressure through small buffers), so virtual
time can never outrun an attached host by more than those buffers hold. A python-can bus gives
no backpressure (a slow reader's socket drops frames), so it is served in real time
(:attr:`PythonCanPort.paces_simulation` is False). The socketcand server binds 127.0.0.1 unless
told otherwise.
"""

from __future__ import annotations

import logging
import queue
import select
import socket
import threading
import time
from collections.abc import Iterable

import can
from can.interfaces.virtual import VirtualBus

from firmware_sim.simbus import SimFrame
from protocol.frames import HOST_BUS

log = logging.getLogger(__name__)

# A port's backlog is latency. A drive's answer queues behind every frame already buffered for
# the host, and while the host works through them the drive's ISO-TP timers (N_Bs, N_Cr = 1 s)
# run in virtual time, the host's in wall time. Left to the kernel's autotuning, the loopback
# buffers grow to 4 MiB (~100 000 frames, ~15 s of simulated bus): a host slower than the
# simulation then saw every multi-frame exchange time out. At 7 frames per period, the bounds
# below keep a stalled host within ~0.3 s of simulated time plus what its own receive buffer
# holds.
OUTBOUND_QUEUE_FRAMES = 1024
"""Frames queued per socketcand client in this process, beyond the kernel's socket buffers."""
SOCKET_SEND_BUFFER_BYTES = 16 * 1024
"""SO_SNDBUF asked for each socketcand client (Linux doubles it: 32 KiB, ~800 frame lines)."""
RAWMODE_GRACE_S = 0.1
"""After "< ok >" to rawmode, frames start this late for a client that sends nothing: python-can
reads that "< ok >" with a single recv, which frames right behind it would corrupt."""
STALLED_CLIENT_S = 5.0
"""A socketcand client that has taken no frame for this long (its queue full all the while) has
stopped reading: it is disconnected, so it cannot hold the drive and the other hosts back.
Until then, in virtual time a full client holds the simulation back (no frame lost); in real
time its frames are dropped and counted."""
SLCAN_WRITE_CHUNK_BYTES = 512
"""Largest single write to the SLCAN pty, well under its buffer, so a write select allowed
never blocks."""


def _drained(inbound: queue.Queue) -> Iterable[tuple[str, int, bytes]]:
    """Everything queued so far, without waiting."""
    while True:
        try:
            yield inbound.get_nowait()
        except queue.Empty:
            return


def format_frame(frame: SimFrame) -> bytes:
    """socketcand rawmode frame line: ``< frame ID SECONDS.USEC DATAHEX >``."""
    seconds = frame.timestamp_ns / 1e9
    return f"< frame {frame.arbitration_id:03X} {seconds:.6f} {frame.data.hex().upper()} >".encode()


def parse_commands(buffer: str) -> tuple[list[str], str]:
    """Split complete ``< ... >`` commands off the front of ``buffer``; returns (commands,
    rest). Text outside angle brackets is discarded."""
    commands = []
    while True:
        start = buffer.find("<")
        if start < 0:
            return commands, ""
        end = buffer.find(">", start)
        if end < 0:
            return commands, buffer[start:] if len(buffer) - start < 1024 else ""
        commands.append(buffer[start + 1:end].strip())
        buffer = buffer[end + 1:]


def parse_send(command: str) -> tuple[int, bytes]:
    """``send ID LEN B0 B1 ...`` (hex) -> (identifier, data); ValueError if malformed."""
    parts = command.split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {command!r}")
    ident = int(parts[1], 16)
    length = int(parts[2], 16)
    data = bytes(int(b, 16) for b in parts[3:])
    if length != len(data) or length > 8 or not 0 <= ident < 0x800:
        raise ValueError(f"malformed frame: {command!r}")
    return ident, data


class _Client:
    def __init__(self, sock: socket.socket, server: SocketcandServer) -> None:
        self.sock = sock
        self.channel: str | None = None
        """The channel it opened (one of the server's)."""
        self.server = server
        self.name = f"socketcand:{sock.getpeername()}"
        self.outbound: queue.Queue[bytes | None] = queue.Queue(OUTBOUND_QUEUE_FRAMES)
        self.ready = threading.Event()
        self.closed = threading.Event()
        self.malformed = 0
        self.dropped = 0
        """Frames not queued for it because its queue was full (real time only)."""
        self._full_since: float | None = None
        threading.Thread(target=self._reader, daemon=True, name=f"{self.name}-rx").start()
        threading.Thread(target=self._writer, daemon=True, name=f"{self.name}-tx").start()

    def _reader(self) -> None:
        buffer = ""
        try:
            self.sock.sendall(b"< hi >")
            state = "open"
            while not self.closed.is_set():
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                commands, buffer = parse_commands(buffer + chunk.decode("ascii", "replace"))
                for command in commands:
                    if state == "open":
                        words = command.split()
                        if len(words) == 2 and words[0] == "open" and words[1] in \
                                self.server.inbound_of:
                            self.channel = words[1]
                            self.sock.sendall(b"< ok >")
                            state = "mode"
                        else:
                            self.sock.sendall(b"< error could not open bus >")
                    elif state == "mode":
                        if command == "rawmode":
                            self.sock.sendall(b"< ok >")
                            state = "raw"
                            # python-can's client reads its "< ok >" with one recv and wants
                            # nothing after it: frames flow at its first command, or after
                            # 0.1 s for a client that only listens
                            threading.Timer(RAWMODE_GRACE_S, self._ready_if_open).start()
                        else:
                            self.sock.sendall(b"< error only rawmode is served >")
                    else:
                        # A command in rawmode proves the client has read its "< ok >":
                        # frames may flow now. Before this, the answer to a request sent at
                        # once was dropped for the first 0.1 s (services failed against a
                        # drive that was already running).
                        self.ready.set()
                        if command.startswith("send "):
                            try:
                                self.server.inbound_of[self.channel].put(
                                    (self.name, *parse_send(command)))
                            except ValueError:
                                self._count_malformed()
                        elif command == "echo":
                            self.enqueue(b"< echo >")  # the writer's turn: never mid-batch
                        else:
                            self._count_malformed()
        except OSError:
            pass
        finally:
            self.close()

    def _ready_if_open(self) -> None:
        if not self.closed.is_set():
            self.ready.set()

    def _count_malformed(self) -> None:
        self.malformed += 1
        self.server.count_malformed()  # the server's total outlives this client

    def enqueue(self, line: bytes) -> None:
        """Queue one line for the writer. While the queue is full: in virtual time wait, in
        real time drop the line and count it; either way a client whose queue has stayed full
        for :data:`STALLED_CLIENT_S` is disconnected. Drops the line once closed or once the
        server was asked to stop."""
        if self.server.drop_when_full:
            try:
                self.outbound.put_nowait(line)
                self._full_since = None
            except queue.Full:
                self.dropped += 1
                self.server.count_dropped()
                now = time.monotonic()
                if self._full_since is None:
                    self._full_since = now
                elif now - self._full_since > STALLED_CLIENT_S:
                    self._disconnect_stalled()
            return
        deadline = time.monotonic() + STALLED_CLIENT_S
        while not self.closed.is_set() and not self.server.stop_requested:
            try:
                self.outbound.put(line, timeout=0.2)
                return
            except queue.Full:
                if time.monotonic() > deadline:
                    self._disconnect_stalled()
                    return

    def _disconnect_stalled(self) -> None:
        log.warning("%s took no frame for %.0f s: disconnected", self.name, STALLED_CLIENT_S)
        self.server.count_stalled()
        self.close()

    def _writer(self) -> None:
        try:
            while True:
                line = self.outbound.get()
                if line is None:
                    return
                batch = [line]
                while len(batch) < 256:
                    try:
                        item = self.outbound.get_nowait()
                    except queue.Empty:
                        break
                    if item is None:
                        self.sock.sendall(b"".join(batch))
                        return
                    batch.append(item)
                self.sock.sendall(b"".join(batch))
        except OSError:
            self.close()

    def close(self) -> None:
        if not self.closed.is_set():
            self.closed.set()
            self.ready.clear()
            try:
                self.outbound.put_nowait(None)
            except queue.Full:
                pass
            try:
                self.sock.shutdown(socket.SHUT_RDWR)  # wakes a writer blocked in sendall
            except OSError:
                pass
            try:
                self.sock.close()
            except OSError:
                pass


class SocketcandServer:
    """A socketcand-protocol server (rawmode) offering the simulated host bus as ``channel``
    and each of ``more_channels`` (network channels such as the rig links ``rig1``, served
    under their own names; :attr:`channel_ports` are their ports for the runner). The server
    itself is the host bus's port."""

    paces_simulation = True
    """A client that reads slowly holds the simulation back (bounded buffers, no loss)."""
    network_channel = HOST_BUS

    def __init__(self, host: str = "127.0.0.1", port: int = 29536, channel: str = "can0",
                 more_channels: tuple[str, ...] = ()) -> None:
        if channel in more_channels or len(set(more_channels)) != len(more_channels):
            raise ValueError(f"socketcand channels must have distinct names: {channel!r}, "
                             f"{', '.join(more_channels)}")
        self.channel = channel
        self.inbound: queue.Queue[tuple[str, int, bytes]] = queue.Queue()
        self.inbound_of = {channel: self.inbound}
        """Frames from the clients of each served channel."""
        for name in more_channels:
            self.inbound_of[name] = queue.Queue()
        self.clients: list[_Client] = []
        self.clients_served = 0
        self.malformed = 0
        """Commands refused from all clients so far (bad syntax, bad frames, wrong state)."""
        self.dropped = 0
        """Frames dropped for full clients so far (real time)."""
        self.stalled = 0
        """Clients disconnected for not reading."""
        self.drop_when_full = False
        """Real time: a full client loses frames instead of holding the simulation back (the
        runner sets it, :meth:`serve_in_real_time`)."""
        self.stop_requested = False
        self._lock = threading.Lock()
        self._listener = socket.create_server((host, port))
        self.address = self._listener.getsockname()
        self.name = f"socketcand:{self.address[0]}:{self.address[1]}"
        self.channel_ports = [_ChannelPort(self, name) for name in more_channels]
        """The ports of ``more_channels``, for the runner."""
        self._closed = threading.Event()  # ends the accept loop
        threading.Thread(target=self._accept, daemon=True, name="socketcand-accept").start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                sock, _ = self._listener.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_SEND_BUFFER_BYTES)
            with self._lock:
                self.clients.append(_Client(sock, self))
                self.clients_served += 1

    def count_malformed(self) -> None:
        with self._lock:
            self.malformed += 1

    def count_dropped(self) -> None:
        with self._lock:
            self.dropped += 1

    def count_stalled(self) -> None:
        with self._lock:
            self.stalled += 1

    def serve_in_real_time(self) -> None:
        """The simulation keeps the wall clock's pace: no client may hold it back."""
        self.drop_when_full = True

    @property
    def counters(self) -> dict[str, int]:
        """Clients seen, commands refused, frames dropped for full clients and clients
        disconnected for not reading, so far (``fcpid sim --json`` reports them)."""
        with self._lock:
            return {"clients": self.clients_served, "malformed_commands": self.malformed,
                    "dropped_frames": self.dropped, "stalled_clients": self.stalled}

    @property
    def attached(self) -> bool:
        """At least one client is in rawmode."""
        with self._lock:
            self.clients = [c for c in self.clients if not c.closed.is_set()]
            return any(c.ready.is_set() for c in self.clients)

    def drain(self) -> Iterable[tuple[str, int, bytes]]:
        return _drained(self.inbound)

    def deliver(self, frames: list[SimFrame], channel: str | None = None) -> None:
        """Queue frames to every rawmode client of ``channel`` (default: the host bus's) but
        their sender (blocks while one is full)."""
        if not frames:
            return
        channel = channel or self.channel
        with self._lock:
            clients = [c for c in self.clients if c.ready.is_set() and not c.closed.is_set()
                       and c.channel == channel]
        for client in clients:
            for frame in frames:
                if frame.sender != client.name:
                    client.enqueue(format_frame(frame))

    def request_stop(self) -> None:
        """Deliveries return within 0.2 s and drop their frames (signal-safe: no lock)."""
        self.stop_requested = True

    def close(self) -> None:
        self._closed.set()
        self._listener.close()
        with self._lock:
            for c in self.clients:
                c.close()


class _ChannelPort:
    """A further channel of a :class:`SocketcandServer` (a rig link): its port for the runner,
    serving the network channel of the same name. The server decides whether hosts are
    attached (on any channel) and is the one to close."""

    paces_simulation = True

    def __init__(self, server: SocketcandServer, channel: str) -> None:
        self.server = server
        self.channel = channel
        self.network_channel = channel
        self.name = f"{server.name}/{channel}"

    @property
    def attached(self) -> bool:
        return self.server.attached

    @property
    def counters(self) -> dict[str, int]:
        return {}

    def drain(self) -> Iterable[tuple[str, int, bytes]]:
        return _drained(self.server.inbound_of[self.channel])

    def deliver(self, frames: list[SimFrame]) -> None:
        self.server.deliver(frames, self.channel)

    def request_stop(self) -> None:
        self.server.request_stop()

    def close(self) -> None:
        pass


class PythonCanPort:
    """Attach the simulation to an existing python-can bus (vcan0, can0, virtual, ...)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        described = bus.channel_info != "unknown"  # python-can's default for "not told"
        self.name = f"python-can:{bus.channel_info if described else type(bus).__name__}"
        self.paces_simulation = isinstance(bus, VirtualBus)
        """python-can's virtual bus queues every frame for its readers in this process, which
        share the simulation's interpreter, so nothing is lost however fast it runs. A socket
        bus (vcan0, can0) drops what a slow reader has no room for, and a real bus cannot carry
        faster than real time: the runner serves those in real time."""

        self.send_errors = 0
        self.receive_errors = 0
        self.last_error: str | None = None
        self.stop_requested = False

    def drain(self) -> Iterable[tuple[str, int, bytes]]:
        while True:
            try:
                msg = self.bus.recv(timeout=0)
            except can.CanError as exc:  # the interface went down: nothing to read this period
                self.receive_errors += 1
                self.last_error = f"receive: {exc}"
                return
            if msg is None:
                return
            if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                continue
            yield self.name, msg.arbitration_id, bytes(msg.data)

    def deliver(self, frames: list[SimFrame]) -> None:
        for frame in frames:
            if self.stop_requested:
                return
            if frame.sender != self.name:
                try:
                    self.bus.send(can.Message(arbitration_id=frame.arbitration_id,
                                              data=frame.data, is_extended_id=False))
                except can.CanError as exc:
                    # a full transmit queue, bus-off, a serial adapter that stopped reading:
                    # the frame never reaches the wire, as on a real node; counted, run on
                    self.send_errors += 1
                    self.last_error = f"send: {exc}"

    @property
    def counters(self) -> dict[str, int | str | None]:
        """What went wrong on this bus so far (``fcpid sim --json`` reports it)."""
        return {"send_errors": self.send_errors, "receive_errors": self.receive_errors,
                "last_error": self.last_error}

    @property
    def attached(self) -> bool:
        return True

    def request_stop(self) -> None:
        """Frames not yet sent this period are dropped (signal-safe: no lock)."""
        self.stop_requested = True

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except can.CanError as exc:  # e.g. an SLCAN adapter unplugged: its close command fails
            self.last_error = f"shutdown: {exc}"


class SlcanPtyPort:
    """The bus offered as an SLCAN (LAWICEL) serial device on a pseudo-terminal: the drive's
    serial link, with the pty standing in for the UART. Connect with python-can's ``slcan``
    interface on :attr:`path`. Standard data frames only; other commands answer BEL."""

    paces_simulation = True
    """Writes block while the host does not read: the pty's buffer is the only backlog."""
    VERSION = b"V1013\r"
    SERIAL = b"NFCPD\r"

    def __init__(self) -> None:
        import os
        import tty

        self._os = os
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.name = f"slcan:{self.path}"
        self.inbound: queue.Queue[tuple[str, int, bytes]] = queue.Queue()
        self.is_open = False
        self.malformed = 0
        self.stop_requested = False
        self._closed = threading.Event()
        self._write_lock = threading.Lock()
        threading.Thread(target=self._reader, daemon=True, name="slcan-rx").start()

    def _write_all(self, data: bytes) -> None:
        """Write ``data`` to the host, waiting while it does not read, until the port closes or
        is asked to stop. The wait is a select, not a blocked write: a signal ends a select,
        while a write blocked before its first byte is restarted after the handler."""
        view = memoryview(data)
        with self._write_lock:
            while view and not self._closed.is_set() and not self.stop_requested:
                try:
                    _, writable, _ = select.select([], [self.master], [], 0.2)
                    if writable:  # a short write fits the room select reported, so never blocks
                        view = view[self._os.write(self.master, view[:SLCAN_WRITE_CHUNK_BYTES]):]
                except (OSError, ValueError):  # closed under us: nothing left to deliver to
                    self._closed.set()
                    return

    def _reply(self, data: bytes) -> None:
        self._write_all(data)

    def _command(self, line: str) -> None:
        if not line:
            return
        head = line[0]
        if head in "Ss":
            self._reply(b"\r")
        elif head in "OL":
            self.is_open = True
            self._reply(b"\r")
        elif head == "C":
            self.is_open = False
            self._reply(b"\r")
        elif head in "Vv":
            self._reply(self.VERSION)
        elif head == "N":
            self._reply(self.SERIAL)
        elif head == "t":
            try:
                ident, length = int(line[1:4], 16), int(line[4])
                data = bytes.fromhex(line[5:5 + 2 * length])
                if length > 8 or len(data) != length or len(line) != 5 + 2 * length:
                    raise ValueError(line)
            except (ValueError, IndexError):
                self.malformed += 1
                self._reply(b"\a")
                return
            self.inbound.put((self.name, ident, data))
            self._reply(b"z\r")
        else:
            self.malformed += 1
            self._reply(b"\a")

    def _reader(self) -> None:
        buffer = b""
        while not self._closed.is_set():
            try:
                chunk = self._os.read(self.master, 4096)
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            *lines, buffer = buffer.split(b"\r")
            for line in lines:
                self._command(line.decode("ascii", "replace").strip("\n"))
            if len(buffer) > 4096:
                buffer = b""
                self.malformed += 1

    @property
    def attached(self) -> bool:
        return self.is_open

    @property
    def counters(self) -> dict[str, int]:
        """Commands refused so far (``fcpid sim --json`` reports them)."""
        return {"malformed_commands": self.malformed}

    def drain(self) -> Iterable[tuple[str, int, bytes]]:
        return _drained(self.inbound)

    def deliver(self, frames: list[SimFrame]) -> None:
        if not self.is_open:
            return
        lines = b"".join(
            b"t%03X%d%s\r" % (f.arbitration_id, len(f.data), f.data.hex().upper().encode())
            for f in frames if f.sender != self.name)
        if lines:
            self._write_all(lines)  # waits while the host does not read: never outrun it

    def request_stop(self) -> None:
        """A waiting delivery returns within 0.2 s and drops the rest (signal-safe: no lock)."""
        self.stop_requested = True

    def close(self) -> None:
        if self.master < 0:
            return  # closed already: the numbers may belong to another file by now
        self._closed.set()
        fds, self.master, self.slave = (self.master, self.slave), -1, -1
        for fd in fds:
            try:
                self._os.close(fd)
            except OSError:
                pass
