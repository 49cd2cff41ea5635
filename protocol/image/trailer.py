"""The signature trailer after the image CRC (MCUboot-style TLV area): its entries and codec."""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from protocol.image.errors import ImageLayoutError, ImageTruncatedError, ImageValueError

TRAILER_MAGIC = 0x6907
"""MCUboot's IMAGE_TLV_INFO_MAGIC: the unprotected TLV area that follows the image."""
TRAILER_INFO_SIZE = 4
TLV_HEADER_SIZE = 4


class TlvType(enum.IntEnum):
    """Trailer entries (MCUboot's type numbers); each may appear once, others are refused."""

    KEYHASH = 0x01
    """SHA-256 of the signer's raw 32-byte Ed25519 public key (names the key)."""
    ED25519 = 0x24
    """Ed25519 signature (64 bytes) of SHA-256(image bytes 0 .. image_length-1)."""


TLV_LENGTHS = {TlvType.KEYHASH: 32, TlvType.ED25519: 64}




@dataclass(frozen=True)
class ImageTrailer:
    """The signature trailer after the image CRC (see :class:`TlvType`)."""

    key_hash: bytes | None
    signature: bytes | None
    size: int
    """Bytes of the trailer, its 4-byte info header included."""


def parse_trailer(trailer: bytes) -> ImageTrailer:
    """Decode the bytes after the image CRC (exactly those bytes); ImageTruncatedError when
    they stop short of what they declare, ImageLayoutError for anything malformed."""
    magic = TRAILER_MAGIC.to_bytes(2, "little")
    if len(trailer) < TRAILER_INFO_SIZE:
        if trailer[:2] == magic[:len(trailer)]:  # the start of a trailer, cut short
            raise ImageTruncatedError(f"signature trailer cut after {len(trailer)} bytes")
        raise ImageLayoutError(f"{len(trailer)} bytes beyond the declared image length are not "
                               "a signature trailer")
    found, total = struct.unpack_from("<HH", trailer)
    if found != TRAILER_MAGIC:
        raise ImageLayoutError(f"{len(trailer)} bytes beyond the declared image length are not "
                               f"a signature trailer (magic 0x{found:04x})")
    if total < TRAILER_INFO_SIZE:
        raise ImageLayoutError(f"signature trailer total {total} is too small")
    if total > len(trailer):
        raise ImageTruncatedError(f"signature trailer declares {total} bytes, only "
                                  f"{len(trailer)} present")
    if total < len(trailer):
        raise ImageLayoutError(f"{len(trailer) - total} bytes after the signature trailer")
    entries: dict[TlvType, bytes] = {}
    offset = TRAILER_INFO_SIZE
    while offset < total:
        if offset + TLV_HEADER_SIZE > total:
            raise ImageLayoutError("trailer entry header runs past the trailer")
        kind_raw, length = struct.unpack_from("<HH", trailer, offset)
        offset += TLV_HEADER_SIZE
        try:
            kind = TlvType(kind_raw)
        except ValueError:
            raise ImageLayoutError(f"unknown trailer entry type 0x{kind_raw:02x}") from None
        if kind in entries:
            raise ImageLayoutError(f"trailer entry {kind.name} appears twice")
        if length != TLV_LENGTHS[kind]:
            raise ImageLayoutError(f"trailer entry {kind.name} is {length} bytes, expected "
                                   f"{TLV_LENGTHS[kind]}")
        if offset + length > total:
            raise ImageLayoutError(f"trailer entry {kind.name} runs past the trailer")
        entries[kind] = trailer[offset:offset + length]
        offset += length
    if TlvType.ED25519 in entries and TlvType.KEYHASH not in entries:
        raise ImageLayoutError("a signature without the key hash that names its key")
    return ImageTrailer(entries.get(TlvType.KEYHASH), entries.get(TlvType.ED25519), total)


def build_trailer(key_hash: bytes, signature: bytes) -> bytes:
    """The trailer of a signed image: KEYHASH then ED25519."""
    entries = ((TlvType.KEYHASH, key_hash), (TlvType.ED25519, signature))
    for kind, value in entries:
        if len(value) != TLV_LENGTHS[kind]:
            raise ImageValueError(f"{kind.name} must be {TLV_LENGTHS[kind]} bytes")
    body = b"".join(struct.pack("<HH", kind, len(value)) + value for kind, value in entries)
    return struct.pack("<HH", TRAILER_MAGIC, TRAILER_INFO_SIZE + len(body)) + body
