"""Services: the UDS (ISO 14229) subset the drive serves over ISO-TP. Pure definitions.

All multi-byte values in service data are big-endian (ISO 14229 convention). The host uses
``udsoncan`` as the client; the drive implements the server side itself
(``firmware_sim/drive/services.py``). Requests go to ``0x600 + node`` and responses come from
``0x580 + node`` (normal 11-bit ISO-TP addressing).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
from dataclasses import dataclass

from construct import Array, Int8ub, Int32sb, Int32ub, Struct

from protocol.image import (
    DIRECTIONS,
    ControllerCoefficients,
    DirectionCoefficients,
    parameter_dids,
)


class Service(enum.IntEnum):
    DIAGNOSTIC_SESSION_CONTROL = 0x10
    ECU_RESET = 0x11
    READ_DATA_BY_IDENTIFIER = 0x22
    SECURITY_ACCESS = 0x27
    WRITE_DATA_BY_IDENTIFIER = 0x2E
    ROUTINE_CONTROL = 0x31
    REQUEST_DOWNLOAD = 0x34
    TRANSFER_DATA = 0x36
    REQUEST_TRANSFER_EXIT = 0x37
    TESTER_PRESENT = 0x3E


POSITIVE_OFFSET = 0x40
NEGATIVE_RESPONSE = 0x7F


class Nrc(enum.IntEnum):
    """Negative response codes used by the drive."""

    GENERAL_REJECT = 0x10
    SERVICE_NOT_SUPPORTED = 0x11
    SUB_FUNCTION_NOT_SUPPORTED = 0x12
    INCORRECT_LENGTH = 0x13
    CONDITIONS_NOT_CORRECT = 0x22
    REQUEST_SEQUENCE_ERROR = 0x24
    REQUEST_OUT_OF_RANGE = 0x31
    SECURITY_ACCESS_DENIED = 0x33
    INVALID_KEY = 0x35
    EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
    REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37
    SECURITY_COUNTER_TOO_LOW = 0x50
    """The downloaded image's security counter is below the running image's or below the
    highest one the drive ever confirmed (ISO 14229-1:2020 name: certificateVerificationFailed
    - invalidTimePeriod: the image is from an older time)."""
    INVALID_SIGNATURE = 0x51
    """The image's Ed25519 signature does not verify with the drive's provisioned key: the
    bytes were altered after signing (ISO: certificateVerificationFailed - invalidSignature)."""
    UNTRUSTED_KEY = 0x52
    """The image is signed, but by a key other than the drive's provisioned one (ISO:
    certificateVerificationFailed - invalidChainOfTrust)."""
    IMAGE_NOT_SIGNED = 0x54
    """The image has no signature trailer (ISO: certificateVerificationFailed -
    invalidFormat)."""
    UPLOAD_DOWNLOAD_NOT_ACCEPTED = 0x70
    GENERAL_PROGRAMMING_FAILURE = 0x72
    WRONG_BLOCK_SEQUENCE_COUNTER = 0x73
    SERVICE_NOT_SUPPORTED_IN_SESSION = 0x7F


class Session(enum.IntEnum):
    DEFAULT = 0x01
    PROGRAMMING = 0x02
    EXTENDED = 0x03


class ResetType(enum.IntEnum):
    HARD = 0x01
    SOFT = 0x03


class RoutineControlType(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    RESULTS = 0x03


class Routine(enum.IntEnum):
    SEQUENCER = 0x0200
    """Run an uploaded segment list tick-exactly (option record: segments)."""
    CLEAR_FAULT_LOG = 0x0201
    SEQUENCER_AT = 0x0202
    """Arm a segment list to start on a given SYNC (option record: SYNC counter u16, then the
    segments). Refused with requestOutOfRange unless that SYNC is 1..30000 periods ahead.
    At the start the loop state is cleared, so a run depends only on what happens from that
    tick on. Results and stop: as SEQUENCER."""
    ERASE_SLOT = 0xFF00
    """Erase the inactive image slot (programming session, unlocked); result: slot u8,
    address u32, size u32."""
    CHECK_SLOT = 0xFF01
    """Verify the downloaded slot (CRC, header, version, hardware/axis: result CheckStatus u8;
    then signature and security counter: a negative response, :data:`IMAGE_REFUSALS`); on
    success the next reset boots it on trial."""


class CheckStatus(enum.IntEnum):
    OK = 0
    TRUNCATED = 1
    CRC = 2
    VERSION = 3
    INVALID = 4
    WRONG_TARGET = 5
    INCOMPLETE = 6


TRANSFER_BLOCK = 1024
"""Data bytes per TransferData (the response to RequestDownload announces 1026 with SID and
counter)."""


class Did(enum.IntEnum):
    """Data identifiers. Identity and versions use the ISO 14229 range, the rest 0xFDxx."""

    PART_NUMBER = 0xF187
    SERIAL_NUMBER = 0xF18C
    HARDWARE_ID = 0xF191
    FIRMWARE_VERSION = 0xF195
    NODE_ID = 0xFD00
    IMAGE_FORMAT_VERSION = 0xFD01
    ACTIVE_IMAGE_CRC = 0xFD02
    IMAGE_HEADER = 0xFD03
    BOOT_STATE = 0xFD04
    """Running slot u8 (0 = A, 1 = B), trial u8 (1 while not yet confirmed)."""
    FAULT_LOG = 0xFD10
    FRAME_COUNTERS = 0xFD11
    TICK_COUNTERS = 0xFD12
    ENCODER_RESOLUTION = 0xFD13
    """u32: counts per revolution of the axis encoder (telemetry D carries its low 16 bits)."""
    WATCHDOG_TICKS = 0xFD20
    TELEMETRY_DIVIDER = 0xFD21
    MOTION_THRESHOLD = 0xFD22
    """Q31 speed (int32) above which a STOP_ON_MOTION segment ends (default 5e-4 rad/s)."""
    TELEMETRY_FRAMES = 0xFD23
    """u8 mask of the telemetry frames sent (bit 0: A ... bit 3: D; default 0x0F). Experiments
    keep A and B (reference, feed-forward, measured speed, command) to leave bus time for the
    rig's truth frame."""
    DRIVE_STATE = 0xFD30
    PARAMETER_BASE = 0xFE00
    """The first of the controller coefficients' DIDs (:data:`PARAMETER_DIDS`)."""


PARAMETER_DIDS: dict[str, int] = parameter_dids()
"""Every controller coefficient (its field of ``ControllerCoefficients``, ``cw.``/``ccw.`` for
a ``DirectionCoefficients`` field) and its DID, value an int32 raw: the numbers are written
out in each field's declaration (:func:`protocol.image.wire`), never derived from field
order, so a reordered or inserted field cannot renumber the bus (tests/protocol/test_uds.py
pins every number)."""
PARAMETER_NAMES: tuple[str, ...] = tuple(sorted(PARAMETER_DIDS, key=PARAMETER_DIDS.__getitem__))
"""The coefficients in the order of their DIDs."""
PARAMETER_BY_DID: dict[int, str] = {did: name for name, did in PARAMETER_DIDS.items()}


def coefficient_names() -> tuple[str, ...]:
    """Every coefficient of the image's parameter block, as :data:`PARAMETER_DIDS` names it."""
    return tuple(name for name in ControllerCoefficients.__dataclass_fields__
                 if name not in DIRECTIONS) + tuple(
        f"{d}.{name}" for d in DIRECTIONS for name in DirectionCoefficients.__dataclass_fields__)


def parameter_did(name: str) -> int:
    """DID of a controller coefficient by name (e.g. ``"kp_q23"``, ``"cw.f_max_q15"``)."""
    return PARAMETER_DIDS[name]


FrameCounters = Struct(
    "received" / Int32ub, "rejected_length" / Int32ub, "rejected_id" / Int32ub,
    "rejected_service" / Int32ub, "isotp_errors" / Int32ub,
)
TickCounters = Struct("ticks" / Int32ub, "missed_sensor" / Int32ub, "missed_sync" / Int32ub)
FaultEntry = Struct("code" / Int32ub, "tick" / Int32ub)

class SegmentFlag(enum.IntFlag):
    STOP_ON_MOTION = 0x01
    """End the segment (go on with the next) on the first tick |measured speed| exceeds the
    motion threshold (DID 0xFD22): the paper's breakaway test stops where motion starts."""


Segment = Struct(
    "mode" / Int8ub,
    "flags" / Int8ub,
    "duration_ticks" / Int32ub,
    "start" / Int32sb,
    "end" / Int32sb,
)
"""A sequencer segment: for ``duration_ticks`` the reference ramps linearly from ``start`` to
``end`` (exactly ``start`` when they are equal), in the image's raw formats: speed Q31, torque
Q15; in position mode the value is the trajectory speed (Q31) and the position target advances
by it every tick from where the previous segment left it."""
SEGMENT_SIZE = Segment.sizeof()
MAX_SEGMENTS = 255
"""The most segments a sequence holds: the results report their count in a u8."""
MAX_SEGMENT_TICKS = (1 << 31) - 1
"""The longest segment, in periods (24 days at 1 kHz): a drive holds its length in an int32."""
SequencerResults = Struct(
    "state" / Int8ub, "segment" / Int8ub, "segments" / Int8ub, "ticks_run" / Int32ub,
    "first_tick" / Int32ub,
)


@dataclass(frozen=True)
class SegmentSpec:
    """One sequencer segment (see :data:`Segment`)."""

    mode: int
    duration_ticks: int
    start: int
    end: int | None = None
    flags: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"mode": self.mode, "flags": int(self.flags),
                "duration_ticks": self.duration_ticks, "start": self.start,
                "end": self.start if self.end is None else self.end}


def encode_segments(segments: list[SegmentSpec]) -> bytes:
    """The option record of a sequencer start."""
    return Array(len(segments), Segment).build([s.as_dict() for s in segments])


ARM_HORIZON_TICKS = 30_000
"""How far ahead (in periods) SEQUENCER_AT may arm a start."""


def encode_armed_segments(start_sync_tick: int, segments: list[SegmentSpec]) -> bytes:
    """The option record of SEQUENCER_AT: the SYNC counter (u16) to start on, the segments."""
    return struct.pack(">H", start_sync_tick & 0xFFFF) + encode_segments(segments)


SEED_SIZE = 16
"""SecurityAccess seed bytes: 128 random bits, fresh for every request."""
KEY_SIZE = 16
"""SecurityAccess key bytes: HMAC-SHA256 truncated to its first 128 bits. ISO 14229 leaves the
key length to the server and ISO-TP carries up to 4095 bytes, so the frame budget does not
force a shorter key; 128 bits keeps the sendKey request (2 + 16 bytes) to three CAN frames
(five for the full 32 bytes) at a forgery chance of 2^-128 per attempt."""


def security_key(seed: bytes, access_secret: bytes) -> bytes:
    """Key for a seed: HMAC-SHA256(access_secret, seed), first :data:`KEY_SIZE` bytes.

    A MAC, not a checksum: without the per-drive secret, no observed (seed, key) pair helps
    compute the key of another seed (a CRC is affine, so one pair gave away every key)."""
    return hmac.new(access_secret, seed, hashlib.sha256).digest()[:KEY_SIZE]


IMAGE_REFUSALS: dict[Nrc, str] = {
    Nrc.IMAGE_NOT_SIGNED: "the image is not signed",
    Nrc.UNTRUSTED_KEY: "the image is signed by another key than the drive's",
    Nrc.INVALID_SIGNATURE: "the image's signature does not verify (altered after signing)",
    Nrc.SECURITY_COUNTER_TOO_LOW: ("the image's security counter is below the running "
                                   "image's or the highest the drive confirmed"),
}
"""The negative responses of CHECK_SLOT after a complete transfer, and what each means."""


def negative_response(service: int, nrc: Nrc) -> bytes:
    return bytes((NEGATIVE_RESPONSE, service & 0xFF, int(nrc)))
