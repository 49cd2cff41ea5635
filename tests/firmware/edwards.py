"""Exact-integer Ed25519 curve arithmetic for building adversarial signatures in the tests
(small-order points, forged equations, non-canonical encodings): a model, not a verifier."""

from __future__ import annotations

import hashlib

P = (1 << 255) - 19
L = (1 << 252) + 27742317777372353535851937790883648493
D = -121665 * pow(121666, -1, P) % P
SQRT_MINUS_1 = pow(2, (P - 1) // 4, P)

Point = tuple[int, int]
IDENTITY: Point = (0, 1)


def add(a: Point, b: Point) -> Point:
    (x1, y1), (x2, y2) = a, b
    t = D * x1 * x2 * y1 * y2 % P
    x3 = (x1 * y2 + x2 * y1) * pow(1 + t, -1, P) % P
    y3 = (y1 * y2 + x1 * x2) * pow(1 - t, -1, P) % P
    return x3, y3


def negate(a: Point) -> Point:
    return (-a[0]) % P, a[1]


def _add_extended(a: tuple[int, int, int, int],
                  b: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """(X:Y:Z:T) + (X:Y:Z:T), the complete formula for a = -1 (no inversion)."""
    x1, y1, z1, t1 = a
    x2, y2, z2, t2 = b
    e, h = (y1 - x1) * (y2 - x2) % P, (y1 + x1) * (y2 + x2) % P
    c, d = 2 * D * t1 * t2 % P, 2 * z1 * z2 % P
    e, f, g, h = h - e, d - c, d + c, h + e
    return e * f % P, g * h % P, f * g % P, e * h % P


def multiply(k: int, a: Point) -> Point:
    result, addend = (0, 1, 1, 0), (a[0], a[1], 1, a[0] * a[1] % P)
    while k:
        if k & 1:
            result = _add_extended(result, addend)
        addend = _add_extended(addend, addend)
        k >>= 1
    inverse = pow(result[2], -1, P)
    return result[0] * inverse % P, result[1] * inverse % P


def x_of(y: int, sign: int) -> int | None:
    """The x with that sign (parity) on the curve at y, or None."""
    x2 = (y * y - 1) * pow(D * y * y + 1, -1, P) % P
    x = pow(x2, (P + 3) // 8, P)
    if (x * x - x2) % P:
        x = x * SQRT_MINUS_1 % P
    if (x * x - x2) % P:
        return None
    if x & 1 != sign:
        x = (-x) % P
    return x


def decode(encoded: bytes) -> Point | None:
    value = int.from_bytes(encoded, "little")
    y = (value & ((1 << 255) - 1)) % P
    x = x_of(y, value >> 255)
    return None if x is None else (x, y)


def encode(a: Point) -> bytes:
    x, y = a
    return (y | ((x & 1) << 255)).to_bytes(32, "little")


BASE: Point = (x_of(4 * pow(5, -1, P) % P, 0) or 0, 4 * pow(5, -1, P) % P)


def _torsion_generator() -> Point:
    """A point of order 8: L times a curve point that is not in the prime-order group."""
    y = 2
    while True:
        x = x_of(y, 0)
        if x is not None:
            t = multiply(L, (x, y))
            if multiply(4, t) != IDENTITY:
                return t
        y += 1


_T8 = _torsion_generator()
SMALL_ORDER: list[Point] = [multiply(i, _T8) for i in range(8)]
"""The eight points of order dividing 8 (the identity first)."""


def small_order_encodings() -> list[bytes]:
    """Every 32-byte string that decodes to a small-order point: the canonical encodings,
    y + p where it fits in 255 bits, and x = 0 with the sign bit set."""
    out = []
    for x, y in SMALL_ORDER:
        out.append(encode((x, y)))
        if y + P < 1 << 255:
            out.append((y + P | ((x & 1) << 255)).to_bytes(32, "little"))
        if x == 0:
            out.append((y | (1 << 255)).to_bytes(32, "little"))
    return out


def challenge(r: bytes, public_key: bytes, message: bytes) -> int:
    """k = SHA-512(R || A || M) mod L."""
    return int.from_bytes(hashlib.sha512(r + public_key + message).digest(), "little") % L
