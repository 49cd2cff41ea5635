"""Hostile images for the parser tests: mutations of a valid image, signed or not, driven by a
random.Random.

Random damage is almost always caught by a CRC; to reach the later checks (version, magic,
layout, values) most mutations rewrite a field and then repair both CRCs, as a buggy or
malicious image builder would. The signature trailer after the image CRC is outside both CRCs,
so its mutations (cut, magic, total, entries) reach the trailer checks directly. A section
grown or shrunk with its declared length and the image length reaches the size checks of each
section kind. The OBSERVER section's fields (every entry of its arrays included) are rewritten
as the PARAMS fields are, often with the OBSERVER flag turned on or off with them and often an
entry past its states, to reach each rule of ``validate_observer``.
"""

from __future__ import annotations

import random
import struct
import zlib
from collections.abc import Callable

from protocol.image import (
    CRC_SIZE,
    HEADER_SIZE,
    OBSERVER_MAX_STATES,
    SECTION_HEADER_SIZE,
    TLV_HEADER_SIZE,
    TRAILER_INFO_SIZE,
    TRAILER_MAGIC,
    DirectionStruct,
    FeatureFlag,
    HeaderStruct,
    ImageError,
    ObserverStruct,
    ParamsStruct,
    SectionKind,
    TlvType,
    image_crc32,
    parse_image,
    split_image,
)
from protocol.scaling import INT32_MAX, INT32_MIN
from tools.gen_firmware_header import struct_fields

_FMT = {"<B": "<B", "<H": "<H", "<L": "<I", "<b": "<b", "<h": "<h", "<l": "<i"}
PARAMS_AT = HEADER_SIZE + SECTION_HEADER_SIZE
"""The PARAMS payload is the first section of every image ``build_image`` writes."""
FLAGS_AT = PARAMS_AT + {n: o for n, o, _ in struct_fields(ParamsStruct)}["flags"]
"""The PARAMS flags field (the OBSERVER flag decides which observer rules apply)."""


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


def _observer_spans() -> list[tuple[int, str, str, int]]:
    """(offset in the OBSERVER payload, struct format, field name, the fewest states that use
    it) of every integer of the section, each array entry on its own: entry (i, j) of phi is
    used when i, j < states, entry i of a vector when i < states, the layout fields always."""
    spans = []
    for name, offset, sub in struct_fields(ObserverStruct):
        if getattr(sub, "fmtstr", None) in _FMT:
            spans.append((offset, _FMT[sub.fmtstr], name, 0))
        else:  # an Array of integers
            width = sub.subcon.sizeof()
            m = OBSERVER_MAX_STATES
            spans += [(offset + k * width, _FMT[sub.subcon.fmtstr], name,
                       max(divmod(k, m)) + 1 if sub.count == m * m else k + 1)
                      for k in range(sub.count)]
    return spans


OBSERVER_SPANS = _observer_spans()


def python_class(data: bytes) -> str:
    """The refusal code of protocol.image for ``data``, "ok" if it parses."""
    try:
        parse_image(data)
    except ImageError as exc:
        return exc.code
    return "ok"


def fix_crcs(data: bytearray, trailer: bytes = b"") -> bytearray:
    """Repair the header CRC and the image CRC (where the buffer is long enough to hold them)
    of an image proper ``data``, then append ``trailer``."""
    if len(data) >= HEADER_SIZE:
        data[HEADER_SIZE - CRC_SIZE:HEADER_SIZE] = struct.pack(
            "<I", zlib.crc32(bytes(data[:HEADER_SIZE - CRC_SIZE])))
    if len(data) >= HEADER_SIZE + CRC_SIZE:
        data[-CRC_SIZE:] = struct.pack("<I", image_crc32(bytes(data[:-CRC_SIZE])))
    return data + trailer


def _parts(data: bytes) -> tuple[bytearray, bytes]:
    """(the image proper, its trailer) of a valid image."""
    image, trailer = split_image(data)
    return bytearray(image), trailer


def _value(rng: random.Random, fmt: str, old: int) -> int:
    bits = struct.calcsize(fmt) * 8
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if fmt[1].islower() else (0,
                                                                                 (1 << bits) - 1)
    return min(hi, max(lo, rng.choice((lo, hi, 0, 1, -1, old + 1, old - 1, rng.randint(lo, hi),
                                       old >> 1, old * 2))))


def set_field(data: bytes, rng: random.Random) -> bytes:
    offset, fmt = rng.choice(SPANS)
    out, trailer = _parts(data)
    old = struct.unpack_from(fmt, out, offset)[0]
    struct.pack_into(fmt, out, offset, _value(rng, fmt, old))
    return bytes(fix_crcs(out, trailer))


def _section_entries(image: bytes) -> list[tuple[int, int, int]]:
    """(offset, kind, length) of every section entry of a valid image proper."""
    entries, offset = [], HEADER_SIZE
    while offset + SECTION_HEADER_SIZE <= len(image) - CRC_SIZE:
        kind, length = struct.unpack_from("<HI", image, offset)
        entries.append((offset, kind, length))
        offset += SECTION_HEADER_SIZE + length
    return entries


def section_table(data: bytes, rng: random.Random) -> bytes:
    """Rewrite the kind or length of a random section entry (then repair the CRCs)."""
    out, trailer = _parts(data)
    at = rng.choice(_section_entries(out))[0]
    if rng.random() < 0.5:
        struct.pack_into("<H", out, at, rng.choice((0, *map(int, SectionKind),
                                                    len(SectionKind) + 1, 0xFFFF)))
    else:
        old = struct.unpack_from("<I", out, at + 2)[0]
        struct.pack_into("<I", out, at + 2, _value(rng, "<I", old))
    return bytes(fix_crcs(out, trailer))


def section_size(data: bytes, rng: random.Random) -> bytes:
    """Grow or shrink one section's payload by a few bytes, its declared length and the
    image length with it: a section table that adds up, with one section of the wrong size
    for its kind (then repair the CRCs)."""
    out, trailer = _parts(data)
    at, _kind, length = rng.choice(_section_entries(out))
    delta = rng.choice((-4, -2, -1, 1, 2, 4, 8, rng.randint(1, 64)))
    delta = max(delta, -length) or 1
    end = at + SECTION_HEADER_SIZE + length
    out[end:end] = rng.randbytes(delta) if delta > 0 else b""
    if delta < 0:
        del out[end + delta:end]
    struct.pack_into("<I", out, at + 2, length + delta)
    struct.pack_into("<I", out, 12, len(out))
    return bytes(fix_crcs(out, trailer))


LUT_KINDS = tuple(k for k in SectionKind if k.name.startswith("LUT_"))


def lut_entry(data: bytes, rng: random.Random) -> bytes:
    """A random int16 in a random entry of a random LUT (negative ones are refused as
    values)."""
    out, trailer = _parts(data)
    kind = rng.choice(LUT_KINDS)
    at, _kind, length = next(e for e in _section_entries(out) if e[1] == kind)
    struct.pack_into("<h", out, at + SECTION_HEADER_SIZE + 2 * rng.randrange(length // 2),
                     rng.randint(-32768, 32767))
    return bytes(fix_crcs(out, trailer))


def observer_field(data: bytes, rng: random.Random) -> bytes:
    """Rewrite one integer of the OBSERVER section (a layout field, with the values that sit on
    each rule's edge, the bound and the derivative's share with their signs and ends; an
    entry past the states; any entry, as any other field), and with it, a third of the time,
    turn the OBSERVER flag on or off; then repair the CRCs."""
    out, trailer = _parts(data)
    at = next(e for e in _section_entries(out) if e[1] == SectionKind.OBSERVER)[0]
    at += SECTION_HEADER_SIZE
    states = out[at]
    layout = [span for span in OBSERVER_SPANS if span[3] == 0]
    unused = [span for span in OBSERVER_SPANS if span[3] > states]  # entries that must be 0
    pick = rng.random()
    offset, fmt, name, _ = rng.choice(layout if pick < 0.4 else unused if unused and pick < 0.7
                                      else OBSERVER_SPANS)
    offset += at
    old = struct.unpack_from(fmt, out, offset)[0]
    if name in ("states", "measured", "disturbance"):
        new = rng.choice((0, 1, 2, 3, 4, 5, 6, 7, 255, min(255, old + 1), max(0, old - 1)))
    elif name == "start_mask":
        new = rng.choice((0, 0xFF, 1 << rng.randrange(8), old | (1 << rng.randrange(8))))
    elif name == "bound_q31":
        new = rng.choice((-1, 0, 1, INT32_MAX, INT32_MIN, old, min(-old, INT32_MAX)))
    elif name == "kd_share_q15":  # the edges of [0, 1] in Q15
        new = rng.choice((-1, 0, 1, 1 << 15, (1 << 15) + 1, INT32_MAX, INT32_MIN, old))
    else:
        new = _value(rng, fmt, old)
    struct.pack_into(fmt, out, offset, new)
    if rng.random() < 1 / 3:
        flags = struct.unpack_from("<H", out, FLAGS_AT)[0]
        struct.pack_into("<H", out, FLAGS_AT, flags ^ int(FeatureFlag.OBSERVER))
    return bytes(fix_crcs(out, trailer))


def magic(data: bytes, rng: random.Random) -> bytes:
    out, trailer = _parts(data)
    return bytes(fix_crcs(bytearray(rng.randbytes(4)) + out[4:], trailer))


def _tlv(kind: int, value: bytes) -> bytes:
    return struct.pack("<HH", kind, len(value)) + value


def trailer(data: bytes, rng: random.Random) -> bytes:
    """A new trailer after the image (CRCs untouched: the trailer is outside them): well
    formed, or with one defect of form: cut, wrong magic or total, an unknown, repeated,
    wrongly sized or overlong entry, a signature without the key hash, bytes after it."""
    image, _old = split_image(data)
    key_hash, signature = rng.randbytes(32), rng.randbytes(64)
    entries = [_tlv(TlvType.KEYHASH, key_hash), _tlv(TlvType.ED25519, signature)]
    defect = rng.choice(("none", "none", "cut", "magic", "total", "unknown", "twice", "size",
                         "overlong", "no key hash", "after", "only key hash", "empty",
                         "entry header"))
    if defect == "unknown":
        entries.insert(rng.randrange(3), _tlv(rng.choice((0, 2, 0x10, 0x20, 0x25, 0xFFFF)),
                                              rng.randbytes(rng.randint(0, 40))))
    elif defect == "twice":
        entries.append(entries[rng.randrange(2)])
    elif defect == "size":
        kind = rng.choice(list(TlvType))
        entries[list(TlvType).index(kind)] = _tlv(kind, rng.randbytes(rng.randint(0, 80)))
    elif defect == "no key hash":
        entries = entries[1:]
    elif defect == "only key hash":
        entries = entries[:1]
    elif defect == "empty":
        entries = []
    elif defect == "entry header":
        entries.append(rng.randbytes(rng.randint(1, TLV_HEADER_SIZE - 1)))
    body = b"".join(entries)
    if defect == "overlong":  # the last entry's value runs past the trailer's total
        body = body[:-rng.randint(1, 20)]
    total = TRAILER_INFO_SIZE + len(body)
    if defect == "total":
        total = rng.choice((0, 1, 3, total - 1, total + 1, rng.randrange(1 << 16)))
    out = struct.pack("<HH", TRAILER_MAGIC if defect != "magic" else rng.randrange(1 << 16),
                      total) + body
    if defect == "cut":
        out = out[:rng.randrange(len(out))]
    elif defect == "after":
        out += rng.randbytes(rng.randint(1, 8))
    return image + out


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
        return data + tail  # after the image (or its trailer): not a trailer, or a cut one
    image, trailer = _parts(data)
    out = bytearray(image[:-CRC_SIZE] + tail + image[-CRC_SIZE:])  # declared length kept
    return bytes(fix_crcs(out, trailer))


def resize(data: bytes, rng: random.Random) -> bytes:
    """Declare another image length, optionally cutting the bytes to match (CRCs repaired
    over the new length where it fits, so the cut lands in the image or its trailer)."""
    out = bytearray(data)
    new = _value(rng, "<I", len(split_image(data)[0]))
    struct.pack_into("<I", out, 12, new)
    if rng.random() < 0.5 and 0 < new < len(out):
        out = out[:new]
    if HEADER_SIZE + CRC_SIZE <= new <= len(out):
        return bytes(fix_crcs(out[:new], bytes(out[new:])))
    return bytes(fix_crcs(out[:HEADER_SIZE], bytes(out[HEADER_SIZE:])))


def random_bytes(data: bytes, rng: random.Random) -> bytes:
    if rng.random() < 0.5:
        return rng.randbytes(rng.randint(0, 200))
    body = bytearray(data[:HEADER_SIZE] + rng.randbytes(rng.randint(0, 300)) + bytes(4))
    struct.pack_into("<I", body, 12, len(body))
    return bytes(fix_crcs(body))


MUTATIONS: tuple[Callable[[bytes, random.Random], bytes], ...] = (
    set_field, set_field, set_field, section_table, section_size, lut_entry, observer_field,
    observer_field,
    magic, flip_bits, truncate, extend, resize, random_bytes, trailer, trailer)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One or two random mutations of a valid image ``data``."""
    out = rng.choice(MUTATIONS)(data, rng)
    if rng.random() < 0.25 and python_class(out) == "ok":
        out = rng.choice(MUTATIONS)(out, rng)
    return out
