"""A socketcand client (rawmode) as a python-can bus, registered as the interface
``fcpid-socketcand`` (pyproject's ``can.interface`` entry point); :func:`host.bus.open_bus`
uses it for ``-i socketcand``.

python-can's own client reads a connection the server closed as "no frame" for ever (and
spins on it), raises OSError from a send into it, and reads the handshake's replies with one
``recv`` each, so frames right behind an ``< ok >`` corrupt it. This one reads lines: every
reply is one ``< ... >`` however the bytes arrive, a closed connection raises
:class:`can.CanOperationError` once (python-can's notifier hands it to its listeners) and the
bus is silent after (a ``recv`` without a timeout raises again), and every line from the
server is treated as hostile input: a line that is not a frame is skipped, never an exception
in the receive thread.
"""

from __future__ import annotations

import re
import select
import socket
import time
from collections import deque
from typing import Any

import can

MAX_LINE_CHARS = 256
"""The longest ``< ... >`` line kept while its ``>`` is awaited: a classic frame line is at most
about 60 characters; anything longer is garbage, dropped up to the next ``<``."""
RECV_BYTES = 65536
"""One ``recv``: the server batches up to 256 lines in one write."""
CONNECT_TIMEOUT_S = 10.0
"""How long the connection and the handshake may take together (python-can's client waits as
long)."""
MAX_HANDSHAKE_FRAMES = 100_000
"""Frames kept while the reply to rawmode is awaited; a server that sends more and never
replies is refused, so it cannot fill the memory."""


IGNORED_OPTIONS = frozenset({"bitrate", "data_bitrate", "fd", "receive_own_messages"})
"""python-can's generic bus options, which a TCP link to a server has no use for."""


class SocketcandError(can.CanInitializationError):
    """The server refused the handshake, or answered it with something else."""


_FRAME_TOKENS = re.compile(r"([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}) ([0-9]{1,12}(?:\.[0-9]{1,9})?)"
                           r"(?: ((?:[0-9A-Fa-f]{2}){0,8}))?")
"""ID (3 hex digits standard, 8 extended), seconds, data: plain digits only (no sign, prefix
or underscore that ``int`` and ``float`` would take)."""


def parse_frame_line(line: str) -> can.Message | None:
    """A rawmode ``< frame ID SECONDS DATAHEX >`` line -> a received message (an 8-digit ID is
    extended, 3 digits standard), or None for any other line or a malformed one."""
    parts = line[1:-1].split()
    if len(parts) not in (3, 4) or parts[0] != "frame":
        return None
    tokens = _FRAME_TOKENS.fullmatch(" ".join(parts[1:]))
    if tokens is None:
        return None
    ident, stamp, data = tokens.group(1), tokens.group(2), tokens.group(3) or ""
    arbitration_id, timestamp, payload = int(ident, 16), float(stamp), bytes.fromhex(data)
    extended = len(ident) == 8
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id, data=payload,
                       is_extended_id=extended, is_rx=True)


def send_line(msg: can.Message) -> str:
    """The rawmode ``< send ID LEN B0 B1 ... >`` line of ``msg`` (classic CAN)."""
    ident = (f"{msg.arbitration_id & 0x1FFFFFFF:08X}" if msg.is_extended_id
             else f"{msg.arbitration_id & 0x7FF:03X}")
    data = bytes(msg.data[:msg.dlc])
    return f"< send {ident} {len(data):X} {' '.join(f'{b:02X}' for b in data)} >".replace(
        "  >", " >")


class LineReader:
    """Splits the server's byte stream into ``< ... >`` lines, whatever the chunks."""

    def __init__(self) -> None:
        self.pending = ""
        self.dropped = 0
        """Characters dropped as garbage (outside any line, or a line too long)."""

    def feed(self, chunk: bytes) -> list[str]:
        """The complete lines in ``chunk`` and what came before it. One pass over the text
        (positions, never re-slicing what is left): a 64 KiB chunk holds a thousand lines."""
        text = self.pending + chunk.decode("ascii", errors="replace")
        lines: list[str] = []
        pos, size = 0, len(text)
        while True:
            start = text.find("<", pos)
            if start < 0:
                self.dropped += size - pos
                pos = size
                break
            self.dropped += start - pos
            end = text.find(">", start)
            if end < 0:  # no ">" left: keep the last "<" for the next chunk if it fits
                last = text.rfind("<", start)
                keep = last if size - last <= MAX_LINE_CHARS else size
                self.dropped += keep - start
                pos = keep
                break
            cut = text.rfind("<", start + 1, end)
            if cut >= 0:  # unfinished lines cut short by the last one before this ">"
                self.dropped += cut - start
                start = cut
            lines.append(text[start:end + 1])
            pos = end + 1
        self.pending = text[pos:]
        return lines


class SocketcandBus(can.BusABC):
    """A bus on ``channel`` of the socketcand server at ``host``:``port``, in rawmode.

    ``tcp_tune``: also acknowledge at once (TCP_QUICKACK, Linux); TCP_NODELAY is always set,
    since every frame is a small write that must not wait for the previous one's ACK."""

    def __init__(self, channel: str, host: str, port: int, tcp_tune: bool = False,
                 can_filters: can.typechecking.CanFilters | None = None,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, **kwargs: Any) -> None:
        unknown = sorted(set(kwargs) - IGNORED_OPTIONS)
        if unknown:  # a misspelt option must not pass for a default
            raise TypeError(f"socketcand takes no option {', '.join(map(repr, unknown))} "
                            "(it takes channel, host, port, tcp_tune, connect_timeout_s)")
        self.channel = channel
        self.channel_info = f"socketcand on {channel}@{host}:{port}"
        self.closed_by_server: str | None = None
        self._quickack = tcp_tune and hasattr(socket, "TCP_QUICKACK")
        self._reader = LineReader()
        self._frames: deque[can.Message] = deque()
        self._frames_due = False  # frames are the server's only after the rawmode request
        deadline = time.monotonic() + connect_timeout_s  # the connection and the handshake
        try:
            self._socket = socket.create_connection((host, int(port)),
                                                    timeout=connect_timeout_s)
        except OSError as exc:
            raise can.CanInitializationError(
                f"cannot connect to the socketcand server at {host}:{port}: {exc}") from exc
        try:
            self._socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect("< hi >", deadline)
            self._send_text(f"< open {channel} >")
            self._expect("< ok >", deadline)
            self._frames_due = True
            self._send_text("< rawmode >")
            self._expect("< ok >", deadline)
            self._socket.settimeout(None)
        except OSError as exc:
            self._socket.close()
            raise SocketcandError(f"socketcand handshake with {host}:{port} failed: "
                                  f"{exc}") from exc
        except BaseException:
            self._socket.close()
            raise
        super().__init__(channel=channel, can_filters=can_filters)

    def _expect(self, reply: str, deadline: float) -> None:
        while True:
            for line in self._lines(max(0.0, deadline - time.monotonic())):
                if line == reply:
                    return
                if line.startswith("< frame ") and self._frames_due:
                    if len(self._frames) > MAX_HANDSHAKE_FRAMES:
                        raise SocketcandError("socketcand: frames and no reply to rawmode")
                    continue  # frames may start before the reply to rawmode is read
                raise SocketcandError(f"socketcand: expected {reply!r}, the server sent "
                                      f"{line[:80]!r}")
            if time.monotonic() >= deadline:
                raise SocketcandError(f"socketcand: no {reply!r} from the server in time")

    def _lines(self, timeout: float) -> list[str]:
        """The lines that arrive within ``timeout`` (one read); the connection's end raises."""
        readable, _, _ = select.select([self._socket], [], [], timeout)
        if not readable:
            return []
        chunk = self._socket.recv(RECV_BYTES)
        if not chunk:
            raise ConnectionResetError("the socketcand server closed the connection")
        if self._quickack:
            self._socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
        lines = self._reader.feed(chunk)
        for line in lines:
            frame = (parse_frame_line(line) if self._frames_due and line.startswith("< frame ")
                     else None)
            if frame is not None:  # anything else after the handshake is skipped
                frame.channel = self.channel
                self._frames.append(frame)
        return lines

    def _send_text(self, text: str) -> None:
        self._socket.sendall(text.encode("ascii"))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._frames:
            return self._frames.popleft(), False
        if self.closed_by_server is not None:
            if timeout is None:  # a wait for ever on a dead connection: say so every time
                raise can.CanOperationError(self.closed_by_server)
            time.sleep(timeout)
            return None, False
        try:
            self._lines(timeout)  # type: ignore[arg-type]  # None: wait for data
        except (OSError, ValueError) as exc:  # ValueError: the socket was closed under us
            self.closed_by_server = (
                str(exc) if isinstance(exc, ConnectionResetError) and not exc.errno
                else f"socketcand connection failed: {exc}")
            raise can.CanOperationError(self.closed_by_server) from None
        return (self._frames.popleft(), False) if self._frames else (None, False)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` (``timeout`` is not used: the write goes to the kernel's buffer)."""
        if self.closed_by_server is not None:
            raise can.CanOperationError(self.closed_by_server)
        try:
            self._send_text(send_line(msg))
        except OSError as exc:
            self.closed_by_server = f"socketcand connection lost: {exc}"
            raise can.CanOperationError(self.closed_by_server) from None

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._socket.close()
        except OSError:
            pass
