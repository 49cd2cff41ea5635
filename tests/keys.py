"""Deterministic deployment keys for tests (derived from fixed labels: tests must repeat; the
product itself has no default key), and a seeded random source for the drives."""

from __future__ import annotations

import hashlib
import random
import struct
import zlib
from collections.abc import Callable

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim.flash import Provisioning
from protocol.image import (
    CRC_SIZE,
    HEADER_SIZE,
    SECTION_HEADER_SIZE,
    SectionKind,
    image_crc32,
    split_image,
)
from protocol.signing import raw_public_key, sign_image


def _derived(label: str) -> bytes:
    return hashlib.sha256(f"fcpid tests: {label}".encode()).digest()


SIGNING_KEY = Ed25519PrivateKey.from_private_bytes(_derived("signing key"))
OTHER_SIGNING_KEY = Ed25519PrivateKey.from_private_bytes(_derived("someone else's key"))
ACCESS_SECRET = _derived("access secret")
PROVISIONING = Provisioning(raw_public_key(SIGNING_KEY), ACCESS_SECRET)


def signed(data: bytes, key: Ed25519PrivateKey = SIGNING_KEY) -> bytes:
    """``data`` signed with the tests' key (or ``key``)."""
    return sign_image(data, key)


def seeded_random(seed: int) -> Callable[[int], bytes]:
    """A repeatable random source for a drive's seeds."""
    return random.Random(seed).randbytes


def design_offset(data: bytes) -> int:
    """The offset of the design record's first byte in an image: informational values no
    check reads, so only the signature can tell it was altered."""
    offset = HEADER_SIZE
    while True:
        kind, length = struct.unpack_from("<HI", data, offset)
        offset += SECTION_HEADER_SIZE
        if kind == SectionKind.DESIGN:
            return offset
        offset += length


def altered_after_signing(data: bytes, offset: int) -> bytes:
    """A signed image with one bit of its image flipped at ``offset`` and both CRCs
    recomputed: the alteration that only the signature can catch."""
    image, trailer = split_image(data)
    altered = bytearray(image)
    altered[offset] ^= 0x01
    altered[HEADER_SIZE - CRC_SIZE:HEADER_SIZE] = struct.pack(
        "<I", zlib.crc32(bytes(altered[:HEADER_SIZE - CRC_SIZE])))
    altered[-CRC_SIZE:] = struct.pack("<I", image_crc32(bytes(altered[:-CRC_SIZE])))
    return bytes(altered) + trailer
