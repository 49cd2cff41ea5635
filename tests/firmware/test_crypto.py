"""The drive's C cryptography (firmware/src/fcpid_sha2.c, fcpid_ed25519.c): the standards'
vectors (FIPS 180-4, RFC 4231, RFC 8032), and ten thousand random and adversarial signatures
whose verdicts must be the `cryptography` package's (what protocol/signing.py and the Python
drive use), on the host build, under UBSan, and on the Cortex-M4."""

from __future__ import annotations

import hashlib
import hmac
import json
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware import crypto
from protocol.signing import raw_public_key
from tests.firmware import edwards

ROOT = Path(__file__).resolve().parents[2]

SHA256_VECTORS = [  # FIPS 180-4 examples (NIST CSRC "SHA256.pdf", "SHA2_Additional")
    (b"abc", "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"),
    (b"", "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"),
    (b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq",
     "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1"),
    (b"a" * 1_000_000, "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0"),
]
SHA512_ABC = ("ddaf35a193617abacc417349ae20413112e6fa4e89a97ea20a9eeee64b55d39a"
              "2192992a274fc1a836ba3c23a3feebbd454d4423643ce80e2a9ac94fa54ca49f")
HMAC_VECTORS = [  # RFC 4231 test cases 1-7 (case 5: the first 128 bits)
    (b"\x0b" * 20, b"Hi There",
     "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?",
     "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50,
     "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50,
     "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\x0c" * 20, b"Test With Truncation", "a3b6167473100ee06e0c796c2955552b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than "
     b"block-size data. The key needs to be hashed before being used by the HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
]
RFC8032_VECTORS = [  # section 7.1: (secret key, public key, message, signature)
    ("9d61b19deffd5a60ba844af492ec2cc44449c5697b326919703bac031cae7f60",
     "d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a", "",
     "e5564300c360ac729086e2cc806e828a84877f1eb8e5d974d873e065224901555fb8821590a33bacc61e3970"
     "1cf9b46bd25bf5f0595bbe24655141438e7a100b"),
    ("4ccd089b28ff96da9db6c346ec114e0f5b8a319f35aba624da8cf6ed4fb8a6fb",
     "3d4017c3e843895a92b70aa74d1b7ebc9c982ccf2ec4968cc0cd55f12af4660c", "72",
     "92a009a9f0d4cab8720e820b5f642540a2b27b5416503f8fb3762223ebdb69da085ac1e43e15996e458f3613"
     "d0f11d8c387b2eaeb4302aeeb00d291612bb0c00"),
    ("c5aa8df43f9f837bedb7442f31dcb7b166d38535076f094b85ce3a2e0b4458f7",
     "fc51cd8e6218a1a38da47ed00230f0580816ed13ba3303ac5deb911548908025", "af82",
     "6291d657deec24024827e69c3abe01a30ce548a284743a445e3680d7db5ac3ac18ff9b538d16f290ae67f760"
     "984dc6594a7c15e9716ed28dc027beceea1ec40a"),
    ("833fe62409237b9d62ec77587520911e9a759cec1d19755b7da901b96dca3d42",
     "ec172b93ad5e563bf4932c70e1245034c35467ef2efd4d64ebf819683467e2bf",
     hashlib.sha512(b"abc").hexdigest(),
     "dc2a4459e7369633a52b1bf277839a00201009a3efbf3ecb69bea2186c26b58909351fc9ac90b3ecfdfbc7c6"
     "6431e0303dca179c138ac17ad9bef1177331a704"),
]
RANDOM_CASES = 10_000


def reference_verdict(signature: bytes, message: bytes, public_key: bytes) -> bool:
    """What protocol/signing.py concludes: the `cryptography` package's verification."""
    try:
        Ed25519PublicKey.from_public_bytes(public_key).verify(signature, message)
    except (InvalidSignature, ValueError):
        return False
    return True


@pytest.mark.parametrize(("data", "digest"), SHA256_VECTORS, ids=["abc", "empty", "448-bit",
                                                                  "million-a"])
def test_sha256_gives_the_fips_vectors(data: bytes, digest: str) -> None:
    assert crypto.sha256(data).hex() == digest


def test_sha512_gives_the_fips_vector_and_hashlib_at_every_padding_length() -> None:
    assert crypto.sha512(b"abc").hex() == SHA512_ABC
    for n in range(0, 300):  # every position of the length field against a block's end
        data = bytes(range(256)) * 2
        assert crypto.sha512(data[:n]) == hashlib.sha512(data[:n]).digest(), n
        assert crypto.sha256(data[:n]) == hashlib.sha256(data[:n]).digest(), n


@pytest.mark.parametrize(("key", "message", "mac"), HMAC_VECTORS,
                         ids=[f"rfc4231-{i}" for i in range(1, 8)])
def test_hmac_sha256_gives_the_rfc4231_vectors(key: bytes, message: bytes, mac: str) -> None:
    assert crypto.hmac_sha256(key, message).hex()[:len(mac)] == mac


@settings(max_examples=300, deadline=None)
@given(key=st.binary(max_size=200), message=st.binary(max_size=600))
def test_sha256_and_hmac_agree_with_hashlib_on_any_bytes(key: bytes, message: bytes) -> None:
    assert crypto.sha256(message) == hashlib.sha256(message).digest()
    assert crypto.hmac_sha256(key, message) == hmac.new(key, message, hashlib.sha256).digest()


@pytest.mark.parametrize("vector", RFC8032_VECTORS, ids=["test1", "test2", "test3", "sha-abc"])
def test_ed25519_verifies_the_rfc8032_vectors_and_refuses_each_bit_flipped(
        vector: tuple[str, str, str, str]) -> None:
    secret, public, message, signature = (bytes.fromhex(part) for part in vector)
    assert raw_public_key(Ed25519PrivateKey.from_private_bytes(secret)) == public
    assert crypto.ed25519_verify(signature, message, public)
    for bit in range(0, 8 * 64, 7):
        flipped = bytearray(signature)
        flipped[bit // 8] ^= 1 << bit % 8
        assert not crypto.ed25519_verify(bytes(flipped), message, public), bit


def _flip(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    bit = rng.randrange(8 * len(out))
    out[bit // 8] ^= 1 << bit % 8
    return bytes(out)


def _forged_for_small_order_key(rng: random.Random, message: bytes) -> tuple[bytes, bytes]:
    """A signature under a small-order public key A that holds with probability 1/ord(A):
    R = [S]B - [j]A for a guessed j = k mod ord(A)."""
    key = rng.choice(edwards.small_order_encodings())
    point = edwards.decode(key)
    assert point is not None
    s = rng.randrange(edwards.L)
    r_point = edwards.add(edwards.multiply(s, edwards.BASE),
                          edwards.negate(edwards.multiply(rng.randrange(8), point)))
    return edwards.encode(r_point) + s.to_bytes(32, "little"), key


def adversarial_case(rng: random.Random, kind: str) -> tuple[bytes, bytes, bytes]:
    """(signature, message, public key) of one kind."""
    signer = Ed25519PrivateKey.from_private_bytes(rng.randbytes(32))
    key = raw_public_key(signer)
    message = rng.randbytes(rng.choice((0, 1, 31, 32, 64, 111, 112, 127, 128, 300)))
    signature = signer.sign(message)
    s = int.from_bytes(signature[32:], "little")
    if kind == "valid":
        return signature, message, key
    if kind == "flip signature":
        return _flip(signature, rng), message, key
    if kind == "flip message":
        return signature, _flip(message or b"\0", rng), key
    if kind == "flip key":
        return signature, message, _flip(key, rng)
    if kind == "S + L":
        return signature[:32] + (s + edwards.L).to_bytes(32, "little"), message, key
    if kind == "S = L, random S":
        return signature[:32] + rng.choice((edwards.L.to_bytes(32, "little"),
                                            rng.randbytes(32))), message, key
    if kind == "small-order key":
        forged, small_key = _forged_for_small_order_key(rng, message)
        return forged, message, small_key
    if kind == "small-order R":
        return rng.choice(edwards.small_order_encodings()) + signature[32:], message, key
    if kind == "identity key, S = 0":
        identity = rng.choice([e for e in edwards.small_order_encodings()
                               if edwards.decode(e) == edwards.IDENTITY])
        return identity + bytes(32), message, identity
    if kind == "non-canonical R":
        y = int.from_bytes(signature[:32], "little") & ((1 << 255) - 1)
        if y + edwards.P < 1 << 255:
            return ((y + edwards.P) | (signature[31] >> 7 << 255)).to_bytes(32, "little") \
                + signature[32:], message, key
        return signature[:31] + bytes([signature[31] ^ 0x80]) + signature[32:], message, key
    if kind == "random key":
        return signature, message, rng.randbytes(32)
    raise ValueError(kind)


KINDS = ("valid", "flip signature", "flip message", "flip key", "S + L", "S = L, random S",
         "small-order key", "small-order R", "identity key, S = 0", "non-canonical R",
         "random key")


def adversarial_cases(count: int, seed: int) -> list[tuple[str, bytes, bytes, bytes]]:
    rng = random.Random(seed)
    return [(kind, *adversarial_case(rng, kind)) for kind in
            (KINDS[i % len(KINDS)] for i in range(count))]


def test_ed25519_verdicts_are_cryptographys_on_ten_thousand_adversarial_signatures() -> None:
    verdicts: Counter[tuple[str, bool]] = Counter()
    for kind, signature, message, key in adversarial_cases(RANDOM_CASES, seed=2026):
        expected = reference_verdict(signature, message, key)
        assert crypto.ed25519_verify(signature, message, key) == expected, (
            kind, signature.hex(), message.hex(), key.hex())
        verdicts[kind, expected] += 1
    # the kinds reach both verdicts where they can: the test holds the C code to cryptography's
    # acceptance, not only to its refusals
    # every kind reached, and the edge kinds reach both verdicts: the C code is held to what
    # cryptography accepts (small-order and non-canonical keys, a cofactorless equation), not
    # only to what it refuses
    assert verdicts["valid", False] == 0 and verdicts["valid", True] > 0
    for kind in ("small-order key", "identity key, S = 0"):
        assert verdicts[kind, True] > 0 and verdicts[kind, False] > 0, kind
    assert sum(verdicts.values()) == RANDOM_CASES


def test_ed25519_under_ubsan_reads_nothing_past_its_message_and_gives_the_same_verdicts() -> None:
    cases = adversarial_cases(440, seed=7)
    proc = subprocess.run([sys.executable, "-m", "firmware.fuzz"], cwd=ROOT, timeout=300,
                          input=json.dumps([{"verify": [s.hex(), m.hex(), k.hex()]}
                                            for _, s, m, k in cases]),
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(results) == len(cases)
    for (kind, signature, message, key), got in zip(cases, results, strict=True):
        expected = int(reference_verdict(signature, message, key))
        assert got == [expected, expected], kind


def test_ed25519_on_the_cortex_m4_gives_the_same_verdicts_and_states_its_cost() -> None:
    m4 = crypto.CortexM4Crypto()
    _secret, public, message, signature = (bytes.fromhex(part) for part in RFC8032_VECTORS[1])
    assert m4.ed25519_verify(signature, message, public)
    assert 1_000_000 < m4.instructions < crypto.VERIFY_MAX_INSTRUCTIONS
    assert m4.stack_bytes < 8192
    for kind, signature, message, key in adversarial_cases(len(KINDS), seed=11):
        assert m4.ed25519_verify(signature, message, key) == reference_verdict(
            signature, message, key), kind
    assert m4.sha256(b"abc").hex() == SHA256_VECTORS[0][1]
    key, message, mac = HMAC_VECTORS[5]
    assert m4.hmac_sha256(key, message).hex() == mac
