"""The socketcand-protocol server (rawmode) the simulated host bus is offered on: what
``fcpid sim --serve-socketcand`` listens with, bound to 127.0.0.1 unless told otherwise.
A slow client blocks the simulation through small buffers, never loses a frame, until it
stalls and is disconnected."""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from collections.abc import Iterable

from firmware_sim.simbus import SimFrame
from firmware_sim.transport import drained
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
        return drained(self.inbound)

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
        return drained(self.server.inbound_of[self.channel])

    def deliver(self, frames: list[SimFrame]) -> None:
        self.server.deliver(frames, self.channel)

    def request_stop(self) -> None:
        self.server.request_stop()

    def close(self) -> None:
        pass


