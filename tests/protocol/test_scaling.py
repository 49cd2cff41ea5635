"""Physical <-> fixed-point conversions of the image header's scalings."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.scaling import Q31_FRAC_BITS, ScalingError, Scalings, quantize

REFERENCE = Scalings(speed_fs_rad_s=0.5, torque_fs_nm=2.0, period_s=1e-3)


@given(st.floats(-1.0, 1.0 - 2.0 ** -31))
def test_quantize_rounds_to_the_nearest_step_half_up(fraction: float) -> None:
    raw = quantize(fraction, Q31_FRAC_BITS, 32)
    assert abs(raw / 2**31 - fraction) <= 2.0 ** -32
    assert raw == math.floor(fraction * 2**31 + 0.5)


@pytest.mark.parametrize("value", [1.0, -1.0 - 2.0 ** -30, math.inf, math.nan])
def test_quantize_refuses_what_does_not_fit_and_names_it(value: float) -> None:
    with pytest.raises(ScalingError, match="gain"):
        quantize(value, Q31_FRAC_BITS, 32, "gain")


@given(st.floats(-0.49, 0.49))
def test_a_speed_survives_its_q31_round_trip_within_half_a_step(speed_rad_s: float) -> None:
    back = REFERENCE.speed_from_q31(REFERENCE.speed_to_q31(speed_rad_s))
    assert abs(back - speed_rad_s) <= 0.5 * REFERENCE.speed_fs_rad_s / 2**31 * (1 + 1e-9)


@given(st.floats(0.0, 1000.0))
def test_ticks_are_the_nearest_whole_number_of_periods_and_at_least_one(seconds: float) -> None:
    ticks = REFERENCE.ticks(seconds)
    assert ticks >= 1
    if seconds >= REFERENCE.period_s:
        assert abs(ticks * REFERENCE.period_s - seconds) <= 0.5 * REFERENCE.period_s * (1 + 1e-9)


def test_ticks_of_the_papers_square_wave_half_period() -> None:
    assert REFERENCE.ticks(0.18) == 180
    assert REFERENCE.ticks(0.0) == 1
