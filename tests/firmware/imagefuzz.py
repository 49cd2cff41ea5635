"""Hostile images for the parser tests: mutations of a valid image, driven by a random.Random.

Random damage is almost always caught by a CRC; to reach the later checks (version, magic,
layout, values) most mutations rewrite a field and then repair both CRCs, as a buggy or
malicious image builder would.
"""

from __future__ import annotations

import random
import struct
import zlib
from collections.abc import Callable

from protocol.image import (
    CRC_SIZE,
    HEADER_SIZE,
    SECTION_HEADER_SIZE,
    DirectionStruct,
    HeaderStruct,
    ImageError,
    ParamsStruct,
    parse_image,
)
from tools.gen_firmware_header import struct_fields

_FMT = {"<B": "<B", "<H": "<H", "<L": "<I", "<b": "<b", "<h": "<h", "<l": "<i"}
PARAMS_AT = HEADER_SIZE + SECTION_HEADER_SIZE
"""The PARAMS payload is the first section of every image ``build_image`` writes."""


def _spans() -> list[tuple[int, str]]:
    """(absolute offset, struct format) of every integer field of the header and PARAMS."""
    spans = []
    for base, st in ((0, HeaderStruct), (PARAMS_AT, ParamsStruct)):
        for _name, offset, sub in struct_fields(st):
            if sub is DirectionStruct:
                spans += [(base + offset + o, _FMT[s.fmtstr])
                          for _n, o, s in struct_fields(DirectionStruct)]
            elif getattr(sub, "fmtstr", None) in _FMT:
                spans.append((base + offset, _FMT[sub.fmtstr]))
    return spans


SPANS = _spans()


def python_class(data: bytes) -> str:
    """The refusal code of protocol.image for ``data``, "ok" if it parses."""
    try:
        parse_image(data)
    except ImageError as exc:
        return exc.code
    return "ok"


def fix_crcs(data: bytearray) -> bytearray:
    """Repair the header CRC and the image CRC (where the buffer is long enough to hold them)."""
    if len(data) >= HEADER_SIZE:
        data[HEADER_SIZE - CRC_SIZE:HEADER_SIZE] = struct.pack(
            "<I", zlib.crc32(bytes(data[:HEADER_SIZE - CRC_SIZE])))
    if len(data) >= HEADER_SIZE + CRC_SIZE:
        data[-CRC_SIZE:] = struct.pack("<I", zlib.crc32(bytes(data[:-CRC_SIZE])))
    return data


def _value(rng: random.Random, fmt: str, old: int) -> int:
    bits = struct.calcsize(fmt) * 8
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if fmt[1].islower() else (0,
                                                                                 (1 << bits) - 1)
    return min(hi, max(lo, rng.choice((lo, hi, 0, 1, -1, old + 1, old - 1, rng.randint(lo, hi),
                                       old >> 1, old * 2))))


def set_field(data: bytes, rng: random.Random) -> bytes:
    offset, fmt = rng.choice(SPANS)
    out = bytearray(data)
    old = struct.unpack_from(fmt, out, offset)[0]
    struct.pack_into(fmt, out, offset, _value(rng, fmt, old))
    return bytes(fix_crcs(out))


def section_table(data: bytes, rng: random.Random) -> bytes:
    """Rewrite the kind or length of a random section entry (then repair the CRCs)."""
    out = bytearray(data)
    entries, offset = [], HEADER_SIZE
    while offset + SECTION_HEADER_SIZE <= len(out) - CRC_SIZE:
        entries.append(offset)
        offset += SECTION_HEADER_SIZE + struct.unpack_from("<I", out, offset + 2)[0]
    at = rng.choice(entries)
    if rng.random() < 0.5:
        struct.pack_into("<H", out, at, rng.choice((0, 1, 2, 3, 4, 5, 6, 0xFFFF)))
    else:
        old = struct.unpack_from("<I", out, at + 2)[0]
        struct.pack_into("<I", out, at + 2, _value(rng, "<I", old))
    return bytes(fix_crcs(out))


def lut_entry(data: bytes, rng: random.Random) -> bytes:
    """A random int16 in a random LUT entry (negative ones are refused as values)."""
    image = parse_image(data)
    n = image.coefficients.lut_points
    out = bytearray(data)
    table = rng.randrange(3)
    start = PARAMS_AT + ParamsStruct.sizeof() + table * (SECTION_HEADER_SIZE + 2 * n) \
        + SECTION_HEADER_SIZE
    struct.pack_into("<h", out, start + 2 * rng.randrange(n), rng.randint(-32768, 32767))
    return bytes(fix_crcs(out))


def magic(data: bytes, rng: random.Random) -> bytes:
    return bytes(fix_crcs(bytearray(rng.randbytes(4) + data[4:])))


def flip_bits(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[:rng.randrange(len(data))]


def extend(data: bytes, rng: random.Random) -> bytes:
    tail = rng.randbytes(rng.randint(1, 8))
    if rng.random() < 0.5:
        return data + tail
    out = bytearray(data[:-CRC_SIZE] + tail + data[-CRC_SIZE:])  # declared length kept
    return bytes(fix_crcs(out))


def resize(data: bytes, rng: random.Random) -> bytes:
    """Declare another image length, optionally cutting the bytes to match (CRCs repaired)."""
    out = bytearray(data)
    new = _value(rng, "<I", len(data))
    struct.pack_into("<I", out, 12, new)
    if rng.random() < 0.5 and 0 < new < len(out):
        out = out[:new]
    return bytes(fix_crcs(out))


def random_bytes(data: bytes, rng: random.Random) -> bytes:
    if rng.random() < 0.5:
        return rng.randbytes(rng.randint(0, 200))
    body = bytearray(data[:HEADER_SIZE] + rng.randbytes(rng.randint(0, 300)) + bytes(4))
    struct.pack_into("<I", body, 12, len(body))
    return bytes(fix_crcs(body))


MUTATIONS: tuple[Callable[[bytes, random.Random], bytes], ...] = (
    set_field, set_field, set_field, section_table, lut_entry, magic, flip_bits, truncate,
    extend, resize, random_bytes)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One or two random mutations of a valid image ``data``."""
    out = rng.choice(MUTATIONS)(data, rng)
    if rng.random() < 0.25 and python_class(out) == "ok":
        out = rng.choice(MUTATIONS)(out, rng)
    return out
