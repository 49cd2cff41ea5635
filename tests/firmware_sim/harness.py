"""A host stand-in for drive tests: setpoints and services on the simulated network."""

from __future__ import annotations

import struct
from collections.abc import Callable

from firmware_sim.flash import Flash, Provisioning
from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from firmware_sim.simbus import SimFrame
from protocol import frames as fr
from protocol import uds
from protocol.frames import Function
from protocol.image import ControllerImage
from protocol.isotp import IsoTpEndpoint
from tests.keys import PROVISIONING, seeded_random


class Harness:
    def __init__(self, image: ControllerImage, node: int = 1, flash: Flash | None = None,
                 frame_filter=None, provisioning: Provisioning | None = PROVISIONING,
                 random_bytes: Callable[[int], bytes] | None = None) -> None:
        """The drive gets the tests' keys (``provisioning=None``: an unprovisioned drive) and
        a seeded random source (``random_bytes``, default seed 0)."""
        self.node = node
        self.net = Network(reference_platform().with_base("none"), {node: image},
                           flashes={node: flash} if flash is not None else None,
                           provisioning={node: provisioning} if provisioning else None,
                           random_bytes=random_bytes or seeded_random(0))
        self.drive = self.net.drives[node]
        self.frames: list[SimFrame] = []
        self.net.taps.append(self._tap)
        self.request_id = fr.can_id(Function.SERVICE_REQUEST, node)
        self.response_id = fr.can_id(Function.SERVICE_RESPONSE, node)
        self.frame_filter = frame_filter or (lambda data: [data])
        self.client = IsoTpEndpoint(self._send_request_frame)
        self.responses: list[bytes] = []

    def _send_request_frame(self, data: bytes) -> None:
        for out in self.frame_filter(data):  # a test may drop or duplicate frames here
            self.net.inject(self.request_id, out)

    def _tap(self, frame: SimFrame) -> None:
        self.frames.append(frame)
        if frame.arbitration_id == self.response_id:
            message = self.client.on_frame(frame.data, frame.timestamp_ns)
            if message is not None:
                self.responses.append(message)

    def of(self, function: Function) -> list[SimFrame]:
        ident = fr.can_id(function, self.node)
        return [f for f in self.frames if f.arbitration_id == ident]

    def setpoint(self, controlword: int, mode: int = 0, value: int = 0) -> None:
        self.net.inject(fr.can_id(Function.SETPOINT, self.node),
                        fr.SETPOINT.encode(controlword, mode, 0, value))
        self.net.step()

    def enable(self, mode: int = 0, value: int = 0) -> None:
        for cw, _ in fr.ENABLE_SEQUENCE:
            self.setpoint(cw, mode, value)

    def uds(self, request: bytes, max_ticks: int = 200) -> bytes | None:
        """Send one request; the response (None if suppressed or none within max_ticks)."""
        self.responses.clear()
        self.client.send(request, self.net.now_ns)
        for _ in range(max_ticks):
            self.net.step()
            self.client.poll(self.net.now_ns)
            if self.responses:
                return self.responses.pop(0)
        return None

    def unlock(self, session: bytes = b"\x10\x03") -> None:
        assert self.uds(session)[0] == 0x50
        seed = self.uds(b"\x27\x01")[2:]
        key = uds.security_key(seed, self.drive.provisioning.access_secret)
        assert self.uds(b"\x27\x02" + key) == b"\x67\x02"


def deploy(h: Harness, data: bytes, *, corrupt_at: int | None = None,
           counters: list[int] | None = None, reset: bool = True) -> dict:
    """The deployment a host performs (unlock in the programming session, erase, download,
    check, and with ``reset`` an ECUReset); returns what each step answered."""
    h.unlock(b"\x10\x02")
    erased = h.uds(b"\x31\x01\xff\x00")
    assert erased[:4] == b"\x71\x01\xff\x00", erased
    _slot, address, _size = struct.unpack(">BII", erased[4:])
    steps = {"download": h.uds(b"\x34\x00\x44" + struct.pack(">II", address, len(data)))}
    payload = bytearray(data)
    if corrupt_at is not None:
        payload[corrupt_at] ^= 0x10
    blocks = [bytes(payload[i:i + 1024]) for i in range(0, len(payload), 1024)]
    counters = counters or [(i + 1) & 0xFF for i in range(len(blocks))]
    steps["transfer"] = [h.uds(bytes((0x36, c)) + b)
                         for c, b in zip(counters, blocks, strict=False)]
    steps["exit"] = h.uds(b"\x37")
    steps["check"] = h.uds(b"\x31\x01\xff\x01")
    if reset:
        steps["reset"] = h.uds(b"\x11\x01")
    return steps
