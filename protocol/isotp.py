"""ISO-TP (ISO 15765-2) for classical CAN, normal addressing: the drive's side, pure.

The drive's firmware segments and reassembles service messages itself. This endpoint is driven
by the caller's clock (integer ns): feed it frames with :meth:`IsoTpEndpoint.on_frame`, call
:meth:`IsoTpEndpoint.poll` for timers and paced consecutive frames, and it hands frames to the
``transmit`` callback. It pads nothing, but accepts padded frames. Protocol errors are counted
in :attr:`IsoTpEndpoint.errors` and never raise to the caller.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

SINGLE, FIRST, CONSECUTIVE, FLOW = 0, 1, 2, 3
FC_CONTINUE, FC_WAIT, FC_OVERFLOW = 0, 1, 2
MAX_PAYLOAD = 4095
N_CR_NS = 1_000_000_000
"""Receiver: longest wait for the next consecutive frame."""
N_BS_NS = 1_000_000_000
"""Sender: longest wait for a flow control frame."""


def stmin_ns(code: int) -> int:
    """Separation time from the flow-control STmin byte (ISO 15765-2 table)."""
    if code <= 0x7F:
        return code * 1_000_000
    if 0xF1 <= code <= 0xF9:
        return (code - 0xF0) * 100_000
    return 0x7F * 1_000_000  # reserved values: use the longest defined time


class IsoTpEndpoint:
    """One ISO-TP link (a request id in, a response id out)."""

    def __init__(self, transmit: Callable[[bytes], None], max_payload: int = MAX_PAYLOAD) -> None:
        self.transmit = transmit
        self.max_payload = max_payload
        self.errors = 0
        # receiving
        self._rx_buffer = bytearray()
        self._rx_expected = 0
        self._rx_sn = 0
        self._rx_deadline = 0
        # sending
        self._tx_pending: deque[bytes] = deque()
        self._tx_waiting_fc = False
        self._tx_fc_deadline = 0
        self._tx_block_left = 0
        self._tx_block_size = 0
        self._tx_stmin = 0
        self._tx_next_ns = 0

    @property
    def busy(self) -> bool:
        """A response is still being sent."""
        return bool(self._tx_pending) or self._tx_waiting_fc

    # -- receive ---------------------------------------------------------------------------
    def on_frame(self, data: bytes, now_ns: int) -> bytes | None:
        """Process one frame from the peer; returns a complete message when one finishes."""
        if not data:
            self.errors += 1
            return None
        kind = data[0] >> 4
        if kind == SINGLE:
            length = data[0] & 0x0F
            if not 1 <= length <= 7 or len(data) < 1 + length:
                self.errors += 1
                return None
            self._rx_expected = 0
            return bytes(data[1:1 + length])
        if kind == FIRST:
            if len(data) < 8:
                self.errors += 1
                return None
            length = ((data[0] & 0x0F) << 8) | data[1]
            if length < 8:
                self.errors += 1
                return None
            if length > self.max_payload:
                self.errors += 1
                self.transmit(bytes((0x30 | FC_OVERFLOW, 0, 0)))
                return None
            self._rx_buffer = bytearray(data[2:8])
            self._rx_expected = length
            self._rx_sn = 1
            self._rx_deadline = now_ns + N_CR_NS
            self.transmit(bytes((0x30 | FC_CONTINUE, 0, 0)))  # any block size, no separation
            return None
        if kind == CONSECUTIVE:
            if not self._rx_expected:
                self.errors += 1  # unexpected consecutive frame: ignored
                return None
            if (data[0] & 0x0F) != self._rx_sn:
                self.errors += 1
                self._rx_expected = 0
                return None
            self._rx_sn = (self._rx_sn + 1) & 0x0F
            self._rx_buffer += data[1:]
            self._rx_deadline = now_ns + N_CR_NS
            if len(self._rx_buffer) >= self._rx_expected:
                message = bytes(self._rx_buffer[:self._rx_expected])
                self._rx_expected = 0
                return message
            return None
        if kind == FLOW:
            self._on_flow_control(data, now_ns)
            return None
        self.errors += 1
        return None

    # -- send ------------------------------------------------------------------------------
    def send(self, payload: bytes, now_ns: int) -> None:
        """Start sending ``payload`` (a new message replaces one still in progress)."""
        if not payload or len(payload) > self.max_payload:
            self.errors += 1
            return
        self._tx_pending.clear()
        self._tx_waiting_fc = False
        if len(payload) <= 7:
            self.transmit(bytes((len(payload),)) + payload)
            return
        self.transmit(bytes((0x10 | (len(payload) >> 8), len(payload) & 0xFF)) + payload[:6])
        rest = payload[6:]
        sn = 1
        for i in range(0, len(rest), 7):
            self._tx_pending.append(bytes((0x20 | sn,)) + rest[i:i + 7])
            sn = (sn + 1) & 0x0F
        self._tx_waiting_fc = True
        self._tx_fc_deadline = now_ns + N_BS_NS

    def _on_flow_control(self, data: bytes, now_ns: int) -> None:
        if not self._tx_waiting_fc or len(data) < 3:
            self.errors += 1
            return
        status = data[0] & 0x0F
        if status == FC_WAIT:
            self._tx_fc_deadline = now_ns + N_BS_NS
            return
        if status != FC_CONTINUE:
            self.errors += 1  # overflow or invalid: abort the transfer
            self._tx_pending.clear()
            self._tx_waiting_fc = False
            return
        self._tx_waiting_fc = False
        self._tx_block_size = data[1]
        self._tx_block_left = data[1]
        self._tx_stmin = stmin_ns(data[2])
        self._tx_next_ns = now_ns
        self.poll(now_ns)

    def poll(self, now_ns: int) -> None:
        """Timers: receive timeout, flow-control timeout, paced consecutive frames."""
        if self._rx_expected and now_ns > self._rx_deadline:
            self.errors += 1
            self._rx_expected = 0
        if self._tx_waiting_fc:
            if now_ns > self._tx_fc_deadline:
                self.errors += 1
                self._tx_pending.clear()
                self._tx_waiting_fc = False
            return
        while self._tx_pending and now_ns >= self._tx_next_ns:
            self.transmit(self._tx_pending.popleft())
            if self._tx_block_size:
                self._tx_block_left -= 1
                if self._tx_block_left == 0 and self._tx_pending:
                    self._tx_waiting_fc = True
                    self._tx_fc_deadline = now_ns + N_BS_NS
                    return
            if self._tx_stmin:
                self._tx_next_ns = now_ns + self._tx_stmin
                return
