"""Saturating fixed-point primitives of the controller image (CMSIS-DSP conventions).

Every function states its operand and result formats, the accumulator width, the rounding
and the saturation in its docstring's first line. Two rules hold throughout:

* **Rounding** is *round half up*: add ``1 << (n-1)`` and shift right arithmetically, so the
  result ``y`` of dividing ``x`` by ``2**n`` satisfies ``-1/2 < y - x/2**n <= 1/2``. Integer
  divisions only ever see non-negative operands and truncate (== floor there), as C does.
* **Saturation**: every narrowing clamps to the destination range; nothing wraps. Products of
  two int32 values always fit the int64 accumulator (``|a*b| <= 2**62``), so an int64 product
  never overflows; sums of int64 values are saturated where they could exceed it.

Python integers are unbounded, so the int64 accumulator is modelled by the range checks the
functions document; a C port uses ``int64_t`` and the same shifts and clamps.
"""

from __future__ import annotations

import math

from protocol.scaling import (
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    INT64_MAX,
    INT64_MIN,
)


def sat16(x: int) -> int:
    """Any integer -> int16, saturating."""
    return INT16_MAX if x > INT16_MAX else INT16_MIN if x < INT16_MIN else x


def sat32(x: int) -> int:
    """Any integer -> int32, saturating."""
    return INT32_MAX if x > INT32_MAX else INT32_MIN if x < INT32_MIN else x


def sat64(x: int) -> int:
    """Any integer -> int64, saturating."""
    return INT64_MAX if x > INT64_MAX else INT64_MIN if x < INT64_MIN else x


def clamp(x: int, lo: int, hi: int) -> int:
    """Clamp ``x`` into ``[lo, hi]`` (``lo <= hi``)."""
    return hi if x > hi else lo if x < lo else x


def rshift_round(x: int, n: int) -> int:
    """int64 >> n, round half up (n >= 1); no saturation needed (magnitude shrinks)."""
    return (x + (1 << (n - 1))) >> n


def lshift_sat32(x: int, n: int) -> int:
    """int32 << n -> int32, saturating (n >= 0)."""
    return sat32(x << n)


def abs_sat32(x: int) -> int:
    """|int32| -> int32, saturating (|INT32_MIN| -> INT32_MAX, as CMSIS arm_abs_q31)."""
    return INT32_MAX if x == INT32_MIN else (x if x >= 0 else -x)


def q15_add(a: int, b: int) -> int:
    """Q15 + Q15 -> Q15, 32-bit sum, exact, saturating."""
    return sat16(a + b)


def q15_sub(a: int, b: int) -> int:
    """Q15 - Q15 -> Q15, 32-bit difference, exact, saturating."""
    return sat16(a - b)


def q15_mul(a: int, b: int) -> int:
    """Q15 * Q15 -> Q15, 32-bit product (Q30), round half up >> 15, saturating (-1*-1)."""
    return sat16((a * b + (1 << 14)) >> 15)


def q31_add(a: int, b: int) -> int:
    """Q31 + Q31 -> Q31, 64-bit sum, exact, saturating."""
    return sat32(a + b)


def q31_sub(a: int, b: int) -> int:
    """Q31 - Q31 -> Q31, 64-bit difference, exact, saturating."""
    return sat32(a - b)


def q31_mul(a: int, b: int) -> int:
    """Q31 * Q31 -> Q31, 64-bit product (Q62), round half up >> 31, saturating (-1*-1)."""
    return sat32((a * b + (1 << 30)) >> 31)


def q31_mul_q15(a_q31: int, b_q15: int) -> int:
    """Q31 * Q15 -> Q31, 64-bit product (Q46), round half up >> 15, saturating."""
    return sat32((a_q31 * b_q15 + (1 << 14)) >> 15)


def mul_shift_sat32(a: int, b: int, shift: int) -> int:
    """int32 * int32 -> int32, 64-bit product, round half up >> shift (>= 1), saturating.

    With ``a`` a Q8.23 gain and ``b`` a Q31 value and ``shift`` = 23, the result is Q31.
    """
    return sat32((a * b + (1 << (shift - 1))) >> shift)


def q31_to_q15(x: int) -> int:
    """Q31 -> Q15, round half up >> 16, saturating (only +1.0 - 2**-32..: INT32_MAX -> 32767)."""
    return sat16((x + (1 << 15)) >> 16)


def q15_to_q31(x: int) -> int:
    """Q15 -> Q31, exact (<< 16)."""
    return x << 16


def interp_q15(y0: int, y1: int, frac_q16: int) -> int:
    """Linear interpolation of two Q15 points at unsigned Q16 fraction f in [0, 1).

    32-bit difference times Q16 -> Q31 intermediate in 64 bits, round half up >> 16; the result
    lies between y0 and y1 so it cannot overflow int16.
    """
    return y0 + (((y1 - y0) * frac_q16 + (1 << 15)) >> 16)


def isqrt_u64(x: int) -> int:
    """floor(sqrt(x)) for 0 <= x < 2**64: exact integer square root (result < 2**32).

    A C port must return the exact floor (e.g. bit-by-bit restoring square root), not a
    float ``sqrt`` whose rounding could differ by one.
    """
    if not 0 <= x < (1 << 64):
        raise ValueError(f"isqrt_u64 argument {x} outside [0, 2**64)")
    return math.isqrt(x)


