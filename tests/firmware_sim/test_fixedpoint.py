"""Property tests of the fixed-point primitives against exact rational arithmetic."""

from __future__ import annotations

import math
from fractions import Fraction

from hypothesis import given
from hypothesis import strategies as st

from firmware_sim import fixedpoint as fx
from protocol.scaling import INT16_MAX, INT16_MIN, INT32_MAX, INT32_MIN, INT64_MAX, INT64_MIN

q15 = st.integers(INT16_MIN, INT16_MAX)
q31 = st.integers(INT32_MIN, INT32_MAX)
i64 = st.integers(INT64_MIN, INT64_MAX)
shift = st.integers(1, 62)


def round_half_up(x: Fraction) -> int:
    """The documented rounding: nearest integer, ties towards +inf."""
    return math.floor(x + Fraction(1, 2))


def clamp(x: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, x))


@given(i64, shift)
def test_rshift_round_is_round_half_up_with_bounded_error(x: int, n: int) -> None:
    exact = Fraction(x, 1 << n)
    y = fx.rshift_round(x, n)
    assert y == round_half_up(exact)
    assert Fraction(-1, 2) < y - exact <= Fraction(1, 2)


@given(q15, q15)
def test_q15_add_sub_saturate_exactly(a: int, b: int) -> None:
    assert fx.q15_add(a, b) == clamp(a + b, INT16_MIN, INT16_MAX)
    assert fx.q15_sub(a, b) == clamp(a - b, INT16_MIN, INT16_MAX)


@given(q31, q31)
def test_q31_add_sub_saturate_exactly(a: int, b: int) -> None:
    assert fx.q31_add(a, b) == clamp(a + b, INT32_MIN, INT32_MAX)
    assert fx.q31_sub(a, b) == clamp(a - b, INT32_MIN, INT32_MAX)


@given(q15, q15)
def test_q15_mul_rounds_half_up_and_saturates(a: int, b: int) -> None:
    exact = Fraction(a * b, 1 << 15)
    y = fx.q15_mul(a, b)
    assert INT16_MIN <= y <= INT16_MAX
    assert y == clamp(round_half_up(exact), INT16_MIN, INT16_MAX)
    if INT16_MIN < y < INT16_MAX:
        assert abs(y - exact) <= Fraction(1, 2)


@given(q31, q31)
def test_q31_mul_rounds_half_up_and_saturates(a: int, b: int) -> None:
    y = fx.q31_mul(a, b)
    assert INT32_MIN <= y <= INT32_MAX
    assert y == clamp(round_half_up(Fraction(a * b, 1 << 31)), INT32_MIN, INT32_MAX)


def test_q31_mul_minus_one_squared_saturates_instead_of_wrapping() -> None:
    assert fx.q31_mul(INT32_MIN, INT32_MIN) == INT32_MAX
    assert fx.q15_mul(INT16_MIN, INT16_MIN) == INT16_MAX


@given(q31, q15)
def test_q31_mul_q15(a: int, b: int) -> None:
    assert fx.q31_mul_q15(a, b) == clamp(round_half_up(Fraction(a * b, 1 << 15)),
                                         INT32_MIN, INT32_MAX)


@given(q31, q31, st.integers(1, 40))
def test_mul_shift_sat32_uses_int64_product(a: int, b: int, n: int) -> None:
    assert INT64_MIN <= a * b <= INT64_MAX  # the accumulator width claim
    assert fx.mul_shift_sat32(a, b, n) == clamp(round_half_up(Fraction(a * b, 1 << n)),
                                                 INT32_MIN, INT32_MAX)


@given(q31, st.integers(0, 40))
def test_lshift_sat32_saturates(x: int, n: int) -> None:
    assert fx.lshift_sat32(x, n) == clamp(x * (1 << n), INT32_MIN, INT32_MAX)


@given(q31)
def test_abs_sat32(x: int) -> None:
    assert fx.abs_sat32(x) == min(abs(x), INT32_MAX)


@given(q31)
def test_q31_q15_conversions(x: int) -> None:
    y = fx.q31_to_q15(x)
    assert y == clamp(round_half_up(Fraction(x, 1 << 16)), INT16_MIN, INT16_MAX)
    assert fx.q15_to_q31(fx.q31_to_q15(fx.q15_to_q31(y))) == fx.q15_to_q31(y)


@given(q15, q15, st.integers(0, (1 << 16) - 1))
def test_interp_q15_stays_between_points_and_rounds(y0: int, y1: int, f: int) -> None:
    y = fx.interp_q15(y0, y1, f)
    exact = y0 + Fraction((y1 - y0) * f, 1 << 16)
    assert y == round_half_up(exact)
    assert min(y0, y1) <= y <= max(y0, y1)


@given(st.integers(0, (1 << 64) - 1))
def test_isqrt_u64_is_exact_floor(x: int) -> None:
    r = fx.isqrt_u64(x)
    assert r * r <= x < (r + 1) * (r + 1)
    assert r < 1 << 32


@given(i64)
def test_sat_functions(x: int) -> None:
    assert fx.sat16(x) == clamp(x, INT16_MIN, INT16_MAX)
    assert fx.sat32(x) == clamp(x, INT32_MIN, INT32_MAX)
    assert fx.sat64(x * 4) == clamp(x * 4, INT64_MIN, INT64_MAX)
