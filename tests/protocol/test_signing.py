"""Signed images (trailer after the image CRC) and the security-access MAC."""

from __future__ import annotations

import hashlib
import hmac
import struct
import zlib
from dataclasses import replace

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from protocol import uds
from protocol.image import (
    HEADER_SIZE,
    TRAILER_MAGIC,
    ControllerImage,
    ImageError,
    ImageLayoutError,
    ImageTruncatedError,
    TlvType,
    build_trailer,
    image_crc32,
    image_trailer,
    parse_header,
    parse_image,
    split_image,
)
from protocol.signing import (
    SignatureCheck,
    check_signature,
    fingerprint,
    image_digest,
    key_hash,
    raw_public_key,
    sign_image,
)
from tests.keys import OTHER_SIGNING_KEY, SIGNING_KEY, altered_after_signing

PUBLIC = raw_public_key(SIGNING_KEY)


@pytest.fixture(scope="module")
def image_bytes(fcpid_image: ControllerImage) -> bytes:
    return fcpid_image.to_bytes()


@pytest.fixture(scope="module")
def signed_bytes(image_bytes: bytes) -> bytes:
    return sign_image(image_bytes, SIGNING_KEY)


def test_signing_appends_a_trailer_and_leaves_the_image_byte_for_byte(
        image_bytes: bytes, signed_bytes: bytes, fcpid_image: ControllerImage) -> None:
    assert signed_bytes[:len(image_bytes)] == image_bytes
    assert len(signed_bytes) == len(image_bytes) + 4 + (4 + 32) + (4 + 64)
    parsed = parse_image(signed_bytes)
    assert parsed == fcpid_image and parsed.crc32 == fcpid_image.crc32  # same identity
    trailer = image_trailer(signed_bytes)
    assert trailer.key_hash == hashlib.sha256(PUBLIC).digest()
    assert trailer.size == len(signed_bytes) - len(image_bytes)
    assert image_trailer(image_bytes) is None


def test_the_end_of_a_signed_image_is_found_from_two_length_fields(signed_bytes: bytes) -> None:
    """What a parser that checks only the CRCs does: image_length from the header, the image
    CRC before it, the trailer's total after it."""
    image_length = struct.unpack_from("<I", signed_bytes, 12)[0]
    assert image_crc32(signed_bytes[:image_length - 4]) == \
        struct.unpack_from("<I", signed_bytes, image_length - 4)[0]
    magic, total = struct.unpack_from("<HH", signed_bytes, image_length)
    assert magic == TRAILER_MAGIC and image_length + total == len(signed_bytes)
    assert split_image(signed_bytes) == (signed_bytes[:image_length],
                                         signed_bytes[image_length:])


def test_the_signature_is_ed25519_over_the_sha256_of_the_image(image_bytes: bytes,
                                                               signed_bytes: bytes) -> None:
    trailer = image_trailer(signed_bytes)
    SIGNING_KEY.public_key().verify(trailer.signature, hashlib.sha256(image_bytes).digest())
    assert image_digest(image_bytes) == hashlib.sha256(image_bytes).digest()


def test_verdicts(image_bytes: bytes, signed_bytes: bytes) -> None:
    assert check_signature(signed_bytes, PUBLIC) is SignatureCheck.VALID
    assert check_signature(image_bytes, PUBLIC) is SignatureCheck.UNSIGNED
    other = sign_image(image_bytes, OTHER_SIGNING_KEY)
    assert check_signature(other, PUBLIC) is SignatureCheck.OTHER_KEY
    assert check_signature(other, raw_public_key(OTHER_SIGNING_KEY)) is SignatureCheck.VALID
    # the right key's hash beside another key's signature: named right, does not verify
    forged = bytearray(other)
    forged[-(64 + 4 + 32):-(64 + 4)] = key_hash(PUBLIC)
    assert check_signature(bytes(forged), PUBLIC) is SignatureCheck.INVALID


def test_any_byte_altered_after_signing_is_caught(signed_bytes: bytes) -> None:
    image_length = len(signed_bytes) - image_trailer(signed_bytes).size
    checked = 0
    for offset in range(0, image_length, 97):
        if HEADER_SIZE - 4 <= offset < HEADER_SIZE or offset >= image_length - 4:
            continue  # the CRC fields themselves: recomputed anyway
        altered = altered_after_signing(signed_bytes, offset)
        try:
            parse_image(altered)
        except ImageError:
            continue  # a changed field the parser refuses by itself
        assert check_signature(altered, PUBLIC) is SignatureCheck.INVALID, offset
        checked += 1
    assert checked >= 10  # most alterations parse: only the signature stands in the way
    data = bytearray(signed_bytes)
    data[-1] ^= 0x80  # the signature itself
    assert check_signature(bytes(data), PUBLIC) is SignatureCheck.INVALID


def test_resigning_replaces_the_old_signature(signed_bytes: bytes, image_bytes: bytes) -> None:
    again = sign_image(signed_bytes, OTHER_SIGNING_KEY)
    assert len(again) == len(signed_bytes)
    assert check_signature(again, raw_public_key(OTHER_SIGNING_KEY)) is SignatureCheck.VALID
    assert sign_image(signed_bytes, SIGNING_KEY) == signed_bytes  # Ed25519 is deterministic


def test_security_counter_is_a_header_field(fcpid_image: ControllerImage) -> None:
    image = replace(fcpid_image, header=replace(fcpid_image.header, security_counter=513),
                    _encoded=b"")
    data = image.to_bytes()
    assert struct.unpack_from("<H", data, 30)[0] == 513
    assert parse_header(data).security_counter == 513 and parse_image(data) == image
    assert fcpid_image.header.security_counter == 0
    with pytest.raises(ImageError):
        replace(image, header=replace(image.header, security_counter=1 << 16),
                _encoded=b"").to_bytes()


def test_every_truncation_of_a_signed_image_is_refused(signed_bytes: bytes,
                                                      image_bytes: bytes) -> None:
    for length in range(len(signed_bytes)):
        if length == len(image_bytes):  # the trailer cut off whole: an unsigned image
            assert check_signature(signed_bytes[:length], PUBLIC) is SignatureCheck.UNSIGNED
            continue
        with pytest.raises(ImageTruncatedError):
            parse_image(signed_bytes[:length])


@pytest.mark.parametrize("trailer,match", [
    (b"\x00\x00\x00\x00", "not a signature trailer"),
    (struct.pack("<HH", TRAILER_MAGIC, 4) + b"\x00", "after the signature trailer"),
    (struct.pack("<HH", TRAILER_MAGIC, 3), "too small"),
    (struct.pack("<HHHH", TRAILER_MAGIC, 8, 0x10, 0), "unknown trailer entry"),
    (struct.pack("<HHHH", TRAILER_MAGIC, 8 + 31, TlvType.KEYHASH, 31) + bytes(31), "expected 32"),
    (struct.pack("<HHHH", TRAILER_MAGIC, 8 + 64, TlvType.ED25519, 64) + bytes(64),
     "without the key hash"),
    (struct.pack("<HHHH", TRAILER_MAGIC, 6, TlvType.KEYHASH, 32)[:6], "runs past"),
    (struct.pack("<HH", TRAILER_MAGIC, 4 + 2 * 36)
     + 2 * (struct.pack("<HH", TlvType.KEYHASH, 32) + bytes(32)), "twice"),
    (build_trailer(bytes(32), bytes(64)) + b"\xff", "after the signature trailer"),
])
def test_malformed_trailers_are_layout_errors(image_bytes: bytes, trailer: bytes,
                                              match: str) -> None:
    with pytest.raises(ImageLayoutError, match=match):
        parse_image(image_bytes + trailer)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_random_damage_to_a_signed_image_never_passes_as_valid(signed_bytes: bytes,
                                                              data: st.DataObject) -> None:
    damaged = bytearray(signed_bytes)
    for _ in range(data.draw(st.integers(1, 4))):
        pos = data.draw(st.integers(0, len(damaged) - 1))
        damaged[pos] = data.draw(st.integers(0, 255))
    candidate = bytes(damaged)
    try:
        parse_image(candidate)
    except ImageError:
        return  # refused cleanly before any signature check
    verdict = check_signature(candidate, PUBLIC)
    assert (verdict is SignatureCheck.VALID) == (candidate == signed_bytes)


def test_fingerprint_names_the_key() -> None:
    assert fingerprint(key_hash(PUBLIC)) == ":".join(
        hashlib.sha256(PUBLIC).hexdigest()[i:i + 4] for i in range(0, 16, 4))
    assert fingerprint(key_hash(PUBLIC)) != fingerprint(key_hash(raw_public_key(
        OTHER_SIGNING_KEY)))
    with pytest.raises(ValueError):
        key_hash(b"short")


# -- security access ---------------------------------------------------------------------------

def crc_key(seed: bytes, secret: bytes) -> bytes:
    """The key before this change: CRC-32(seed || secret)."""
    return zlib.crc32(seed + secret).to_bytes(4, "big")


def crc_forgery(seed1: bytes, key1: bytes, seed2: bytes, secret_length: int) -> bytes:
    """The affine attack: the key of seed2 from one observed (seed1, key1), no secret."""
    zeros = bytes(secret_length)
    delta = zlib.crc32(seed1 + zeros) ^ zlib.crc32(seed2 + zeros)
    return (int.from_bytes(key1, "big") ^ delta).to_bytes(4, "big")


def test_the_crc_forgery_worked_on_the_old_key() -> None:
    secret = b"fcpid-demo-secret"
    seed1, seed2 = bytes.fromhex("01020304"), bytes.fromhex("a0b0c0d0")
    assert crc_forgery(seed1, crc_key(seed1, secret), seed2, len(secret)) == \
        crc_key(seed2, secret)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=32, max_size=32), st.binary(min_size=16, max_size=16),
       st.binary(min_size=16, max_size=16))
def test_the_key_is_a_truncated_hmac_and_not_affine(secret: bytes, seed1: bytes,
                                                    seed2: bytes) -> None:
    assume(secret != bytes(32))  # the zero secret is the keyless map itself
    key1 = uds.security_key(seed1, secret)
    assert len(key1) == uds.KEY_SIZE == 16  # 128 bits
    assert key1 == hmac.new(secret, seed1, hashlib.sha256).digest()[:16]
    if seed1 != seed2:
        key2 = uds.security_key(seed2, secret)
        assert key2 != key1
        # the CRC relation key2 = key1 ^ f(seed1) ^ f(seed2), with f the keyless map
        keyless = [uds.security_key(s, bytes(32)) for s in (seed1, seed2)]
        affine = bytes(a ^ b ^ c for a, b, c in zip(key1, *keyless, strict=True))
        assert affine != key2


def test_a_changed_secret_changes_the_key() -> None:
    seed = bytes(range(16))
    a, b = bytes(32), bytes(31) + b"\x01"
    assert uds.security_key(seed, a) != uds.security_key(seed, b)
