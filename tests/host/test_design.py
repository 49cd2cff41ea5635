"""The float segment friction model against the paper's equations."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from host.design import SegmentFrictionModel, m_dyna_slope, static_shape
from protocol.image import FrictionParams

TABLE1_CW = FrictionParams(f_max=0.286, f_k=0.107, omega_s=0.002, m_v=0.025)


@given(st.floats(0.51, 0.999), st.floats(1e-4, 1.0))
def test_static_zone_is_continuous_at_both_ends(f_yh: float, t_yh: float) -> None:
    m = SegmentFrictionModel(TABLE1_CW, f_yh, 0.004)
    assert m.m_sta(0.0, t_yh) == pytest.approx(0.0, abs=1e-12)  # eq 5, first line
    assert m.m_sta(t_yh, t_yh) == pytest.approx(TABLE1_CW.f_max, rel=1e-9)  # eq 5, second


def test_eq4_eq6_constants() -> None:
    m = SegmentFrictionModel(TABLE1_CW, 0.99, 0.004)
    assert m.k1 == pytest.approx(0.286 / (1 - 1.98))
    assert m.k2 == pytest.approx(2 / 0.98)
    assert m.k3(0.01) == pytest.approx(math.log(99) / 0.01)


def test_static_shape_does_not_depend_on_t_yh_or_f_max() -> None:
    m = SegmentFrictionModel(TABLE1_CW, 0.95, 0.004)
    for t_yh in (0.003, 0.05):
        for tau in (0.0, 0.25, 0.5, 1.0):
            assert m.m_sta(tau * t_yh, t_yh) / TABLE1_CW.f_max == pytest.approx(
                static_shape(tau, 0.95), abs=1e-12)


def test_stribeck_curve_limits_and_eq10() -> None:
    m = SegmentFrictionModel(TABLE1_CW, 0.99, 0.004)
    assert m.m_dyna(1e-9) == pytest.approx(0.286, rel=1e-6)  # eq 8
    assert m.m_dyna(-1e-9) == pytest.approx(-0.286, rel=1e-6)
    assert m.m_dyna(1.0) == pytest.approx(0.107 + 0.025, rel=1e-9)  # eq 9 for w >> w_s
    assert m.m_dyna(0.002) == pytest.approx(m.f_ms + 0.025 * 0.002)  # eq 10
    assert m.f_ms == pytest.approx(0.3679 * 0.286 + 0.6321 * 0.107, rel=1e-4)


def test_eq12_transition_time() -> None:
    m = SegmentFrictionModel(TABLE1_CW, 0.99, 0.004)
    assert m.t_yh(0.16) == pytest.approx(0.01)


@given(st.floats(1e-5, 0.05))
def test_the_stribeck_slope_is_the_derivative_of_eq7(speed: float) -> None:
    m = SegmentFrictionModel(TABLE1_CW, 0.99, 0.004)
    h = speed * 1e-6
    numeric = (m.m_dyna(speed + h) - m.m_dyna(speed - h)) / (2 * h)
    assert m_dyna_slope(TABLE1_CW, speed) == pytest.approx(numeric, rel=1e-5, abs=1e-6)
    assert m_dyna_slope(TABLE1_CW, -speed) == m_dyna_slope(TABLE1_CW, speed)  # a magnitude
