"""Image signatures (MCUboot-style): Ed25519 over the SHA-256 of the image proper, in the
trailer after the image CRC (format: :mod:`protocol.image`). Pure: keys come in as objects or
bytes, nothing is read from or written to files here.

The signed message is ``SHA-256(image bytes 0 .. image_length-1)``, as MCUboot signs with
Ed25519: a bootloader hashes the slot as it reads it and verifies 32 bytes. The key is named in
the trailer by ``SHA-256(raw public key)``, so a drive tells "signed by another key" from
"altered after signing".
"""

from __future__ import annotations

import enum
import hashlib

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from protocol.image import build_trailer, parse_image, parse_trailer, split_image

PUBLIC_KEY_SIZE = 32
FINGERPRINT_BYTES = 8
"""A key's fingerprint, as shown to people: the first 8 bytes of its key hash, in hex."""
ED25519_ORDER = (1 << 252) + 27742317777372353535851937790883648493
"""L, the order of Ed25519's base point: a signature's S is below it (RFC 8032)."""
_FIELD = (1 << 255) - 19
_CURVE_D = -121665 * pow(121666, -1, _FIELD) % _FIELD


class SignatureCheck(enum.Enum):
    """What the drive concludes about an image's signature."""

    VALID = "valid"
    UNSIGNED = "unsigned"
    OTHER_KEY = "other key"
    INVALID = "invalid"


def image_digest(image: bytes) -> bytes:
    """The signed message: SHA-256 of the image proper (the bytes its CRC seals)."""
    return hashlib.sha256(image).digest()


def raw_public_key(key: Ed25519PublicKey | Ed25519PrivateKey) -> bytes:
    """The 32-byte public key (of a private key: its public half)."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return public.public_bytes(Encoding.Raw, PublicFormat.Raw)


def key_hash(public_key: bytes) -> bytes:
    """SHA-256 of a raw 32-byte Ed25519 public key: the trailer's KEYHASH entry."""
    if len(public_key) != PUBLIC_KEY_SIZE:
        raise ValueError(f"an Ed25519 public key is {PUBLIC_KEY_SIZE} bytes, not "
                         f"{len(public_key)}")
    return hashlib.sha256(public_key).digest()


def fingerprint(hash_of_key: bytes) -> str:
    """How a key is shown: the first bytes of its key hash in hex, grouped by two bytes."""
    text = hash_of_key[:FINGERPRINT_BYTES].hex()
    return ":".join(text[i:i + 4] for i in range(0, len(text), 4))


def sign_image(data: bytes, private_key: Ed25519PrivateKey) -> bytes:
    """``data`` (an image, signed or not) with a fresh trailer signed by ``private_key``.
    The image is verified first: nothing that a drive would refuse gets signed."""
    parse_image(data)
    image, _old_trailer = split_image(data)
    signature = private_key.sign(image_digest(image))
    return image + build_trailer(key_hash(raw_public_key(private_key)), signature)


def signature_defect(signature: bytes) -> str | None:
    """Why a 64-byte Ed25519 signature can verify under no key at all, or None when its form
    is sound; needs no key. The trailer holds no digest of the image (the signature covers
    it), so without the key this is all that can be told: R must be the canonical encoding of
    a curve point and S a reduced scalar, as verifiers require (RFC 8032 section 5.1.7; a
    verifier compares R with a point it computes, so any other R never matches)."""
    r, s = signature[:32], signature[32:]
    if int.from_bytes(s, "little") >= ED25519_ORDER:
        return "its S half is not below the group order"
    y = int.from_bytes(r, "little") & ((1 << 255) - 1)
    if y >= _FIELD:
        return "its R half is not a canonical point encoding"
    x2 = (y * y - 1) * pow(_CURVE_D * y * y + 1, -1, _FIELD) % _FIELD
    if x2 == 0 and r[31] >> 7:
        return "its R half is not a canonical point encoding"
    if x2 and pow(x2, (_FIELD - 1) // 2, _FIELD) != 1:
        return "its R half is not a point of the curve"
    return None


def check_signature(data: bytes, public_key: bytes) -> SignatureCheck:
    """Verify an image's trailer against the drive's raw 32-byte public key. ``data`` must
    already parse (:func:`protocol.image.parse_image`)."""
    image, trailer_bytes = split_image(data)
    if not trailer_bytes:
        return SignatureCheck.UNSIGNED
    trailer = parse_trailer(trailer_bytes)
    if trailer.signature is None:
        return SignatureCheck.UNSIGNED
    if trailer.key_hash != key_hash(public_key):
        return SignatureCheck.OTHER_KEY
    try:
        Ed25519PublicKey.from_public_bytes(public_key).verify(trailer.signature,
                                                              image_digest(image))
    except InvalidSignature:
        return SignatureCheck.INVALID
    return SignatureCheck.VALID
