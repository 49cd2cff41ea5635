"""10⁵ random and malformed frames on the service request identifier into the running
STM32G474 build (the emulated board): ISO-TP sequence errors, bad lengths, flow control out of
place, every service with garbage, oversize downloads, and real unlocks and deployments
among them so the deep states are reached. The CPU never faults,
never hangs, writes nowhere but its RAM, its registers and its flash region, answers every
frame as the Python drive's ISO-TP link and UDS server do (frame for frame), and still
answers an image read afterwards."""

from __future__ import annotations

import random

import pytest

from firmware.stm32g4 import EmulatedG4Board
from firmware.uds import DriveFacts
from firmware_sim.drive.services import UdsServer
from firmware_sim.flash import SLOT_BASE, Flash, slot_bytes
from host.params import ControllerParams
from protocol import uds
from protocol.frames import DriveState
from protocol.image import HEADER_SIZE
from protocol.isotp import IsoTpEndpoint
from tests.firmware.test_isotp_link import _segments
from tests.firmware.test_uds_server import (
    IDENTITY,
    PythonDrive,
    World,
    _drive,
    make_world,
)
from tests.keys import ACCESS_SECRET

FRAMES = 100_000


@pytest.fixture(scope="module")
def world(reference_params: ControllerParams) -> World:
    return make_world(reference_params)


class PythonServiceLink:
    """The Python drive's path for the service request identifier: ISO-TP, then the server."""

    def __init__(self, flash: Flash, world: World) -> None:
        facts = DriveFacts(int(DriveState.SWITCH_ON_DISABLED), 0, False, True, IDENTITY,
                           world.factory.header.security_counter)
        self.sent: list[bytes] = []
        drive = PythonDrive(flash, facts, world.factory, random.Random(7).randbytes)
        drive.config.serial_number, drive.config.firmware_version = ("G4-0001",
                                                                    "fcpid-drive-c 0.1.0")
        drive.config.encoder_counts_per_rev = 0
        drive.node_id = IDENTITY[1]
        drive.watchdog_ticks = drive.telemetry_divider = drive.telemetry_mask = 0
        drive.motion_threshold_q31 = 0
        self.isotp = drive.isotp = IsoTpEndpoint(self.sent.append)
        self.server = UdsServer(drive)

    def frame(self, data: bytes, now: int) -> list[bytes]:
        request = self.isotp.on_frame(data, now)
        if request is not None:
            response = self.server.handle(request, now)
            if response:
                self.isotp.send(response, now)
        return self._take()

    def poll(self, now: int) -> list[bytes]:
        self.isotp.poll(now)
        self.server.poll(now)
        return self._take()

    def _take(self) -> list[bytes]:
        sent, self.sent[:] = list(self.sent), []
        return sent


def _single(payload: bytes) -> bytes:
    return bytes((len(payload),)) + payload


def _response(frames: list[bytes]) -> bytes | None:
    """The message in a drive's frames (a single frame, or a first frame and its consecutive
    frames, all of them), or None."""
    if not frames or not frames[0]:
        return None
    kind = frames[0][0] >> 4
    if kind == 0:
        return frames[0][1:1 + (frames[0][0] & 0x0F)]
    if kind != 1 or len(frames[0]) < 2:
        return None
    length = (frames[0][0] & 0x0F) << 8 | frames[0][1]
    payload = frames[0][2:] + b"".join(f[1:] for f in frames[1:] if f and f[0] >> 4 == 2)
    return payload[:length] if len(payload) >= length else None


class Hostile:
    """Draws the frames: garbage of every shape, and now and then a real step."""

    def __init__(self, rng: random.Random, data: bytes) -> None:
        self.rng, self.data, self.seed = rng, data, b""
        self.block = 0
        self.step = 0

    def _script(self) -> bytes:
        """The next step of a deployment (session, seed, key, erase, download, the blocks,
        exit, check), round and round: with garbage between them, they reach deep states."""
        blocks = -(-len(self.data) // 1024)
        steps = 5 + blocks + 2
        position, self.step = self.step % steps, self.step + 1
        if position == 0:
            return b"\x10\x02"
        if position == 1:
            return b"\x27\x01"
        if position == 2:
            return b"\x27\x02" + (uds.security_key(self.seed, ACCESS_SECRET) if self.seed
                                  else bytes(16))
        if position == 3:
            return b"\x31\x01\xff\x00"
        if position == 4:
            return b"\x34\x00\x44" + SLOT_BASE[1].to_bytes(4, "big") + len(
                self.data).to_bytes(4, "big")
        if position < 5 + blocks:
            n = position - 4
            return bytes((0x36, n & 0xFF)) + self.data[(n - 1) * 1024:n * 1024]
        return b"\x37" if position == 5 + blocks else b"\x31\x01\xff\x01"

    def request(self) -> bytes:
        rng = self.rng
        choice = rng.random()
        if choice < 0.55:
            return self._script()
        if choice < 0.60:
            return rng.choice([b"\x10\x03", b"\x10\x01", b"\x27\x01", b"\x31\x01\xff\x01",
                               b"\x37", b"\x3e\x00", b"\x11\x01"])
        if choice < 0.64:
            self.block = 0
            size = rng.choice([len(self.data), 0, 1 << 20, rng.randrange(1 << 32)])
            return b"\x34\x00\x44" + SLOT_BASE[1].to_bytes(4, "big") + size.to_bytes(4, "big")
        if choice < 0.70:
            self.block += 1
            chunk = self.data[(self.block - 1) * 1024:self.block * 1024] or rng.randbytes(1030)
            return bytes((0x36, self.block & 0xFF)) + chunk
        sid = rng.choice([0x10, 0x11, 0x22, 0x27, 0x2E, 0x31, 0x34, 0x36, 0x37, 0x3E,
                          rng.randrange(256)])
        return bytes((sid,)) + rng.randbytes(rng.choice([0, 1, 2, 3, 5, 10, 40, 300]))

    def frames(self) -> list[bytes]:
        rng = self.rng
        if rng.random() < 0.3:
            frame = bytearray(rng.randbytes(rng.randrange(0, 9)))
            if frame and rng.random() < 0.7:
                frame[0] = (rng.randrange(5) << 4) | (frame[0] & 0x0F)
            return [bytes(frame)]
        message = self.request()
        if len(message) <= 7:
            return [_single(message)]
        frames = _segments(message)
        if rng.random() < 0.1:  # a sequence error, a lost frame or a truncated one
            i = rng.randrange(len(frames))
            frames[i] = rng.choice([frames[i][:1], bytes((0x2F,)) + frames[i][1:], b""])
        return frames


def test_a_hundred_thousand_hostile_frames_into_the_running_part(world: World) -> None:
    pair = _drive(world)
    start = bytes(pair.flash.data)
    python_flash, board_flash = Flash(None), Flash(None)
    python_flash.data[:] = board_flash.data[:] = start
    python = PythonServiceLink(python_flash, world)
    board = EmulatedG4Board(board_flash, count_instructions=False,
                            random_bytes=random.Random(7).randbytes)
    assert board.boot(IDENTITY).status == "ok"
    board.start_services(IDENTITY)
    strays = board.watch_writes()
    hostile = Hostile(random.Random(26), world.downloads["signed"])
    now, sent = 0, 0
    reached: set[bytes] = set()
    while sent < FRAMES:
        for frame in hostile.frames():
            now += hostile.rng.choice((1000, 100_000, 2_000_000))
            expected = python.frame(frame, now)
            assert board.service_frame(frame, now) == expected, (sent, frame.hex())
            sent += 1
            response = _response(expected)
            if response is None and expected and expected[0][0] >> 4 == 1 \
                    and hostile.rng.random() < 0.9:  # a tester's flow control, mostly
                flow = python.frame(b"\x30\x00\x00", now)
                assert board.service_frame(b"\x30\x00\x00", now) == flow
                sent += 1
                response = _response(expected + flow)
            if response and response[0] != 0x7F:
                reached.add(response[:5] if response[:4] == b"\x71\x01\xff\x01"
                            else response[:2])
                if response[:2] == b"\x67\x01":
                    hostile.seed = response[2:]
        if hostile.rng.random() < 0.02:
            now += hostile.rng.choice((10_000_000, 1_100_000_000, 5_100_000_000))
            assert board.service_poll(now) == python.poll(now)
    # the deep states were reached: sessions, an unlock, erases, downloads, blocks, exits and
    # a check that verified the signature and armed the image
    assert {b"\x50\x02", b"\x67\x02", b"\x71\x01", b"\x74\x20", b"\x76\x01", b"\x77",
            b"\x71\x01\xff\x01\x00"} <= reached, \
        " ".join(sorted(r.hex() for r in reached))
    assert strays == []
    assert bytes(board_flash.data) == bytes(python_flash.data)
    # afterwards it still answers an image read (a multi-frame response, flow-controlled)
    now += 6_000_000_000
    board.service_poll(now)
    python.poll(now)
    first = board.service_frame(_single(b"\x22" + uds.Did.IMAGE_HEADER.to_bytes(2, "big")), now)
    assert first is not None and first[0][0] >> 4 == 1
    rest = board.service_frame(b"\x30\x00\x00", now)
    assert rest is not None
    payload = first[0][2:] + b"".join(frame[1:] for frame in rest)
    header = slot_bytes(board_flash, pyboot_slot(board))[:HEADER_SIZE]
    assert payload[:3 + HEADER_SIZE] == b"\x62\xfd\x03" + header


def pyboot_slot(board: EmulatedG4Board) -> int:
    """The slot the board booted (its boot result)."""
    raw = bytes(board.uc.mem_read(board.info.address("fcpid_g4_boot_result"), 8))
    return raw[4]
