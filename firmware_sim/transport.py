"""Edges between the simulated network and the outside: a python-can bus, an SLCAN pty (the
socketcand server is :mod:`firmware_sim.socketcand_server`).

Each port gives the simulation the frames it received (:meth:`drain`) and takes the frames the
simulation put on the bus (:meth:`deliver`). The socketcand and SLCAN ports never drop frames: a
slow receiver blocks the simulation (TCP or pty backpressure through small buffers), so virtual
time can never outrun an attached host by more than those buffers hold. A python-can bus gives
no backpressure (a slow reader's socket drops frames), so it is served in real time
(:attr:`PythonCanPort.paces_simulation` is False).
"""

from __future__ import annotations

import logging
import queue
import select
import threading
from collections.abc import Iterable

import can
from can.interfaces.virtual import VirtualBus

from firmware_sim.simbus import SimFrame

log = logging.getLogger(__name__)

SLCAN_WRITE_CHUNK_BYTES = 512
"""Largest single write to the SLCAN pty, well under its buffer, so a write select allowed
never blocks."""



def drained(inbound: queue.Queue) -> Iterable[tuple[str, int, bytes]]:
    """Everything queued so far, without waiting."""
    while True:
        try:
            yield inbound.get_nowait()
        except queue.Empty:
            return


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
        return drained(self.inbound)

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
