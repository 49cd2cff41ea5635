"""Experiment metrics on synthetic signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.metrics import (
    RESPONSE_BAND_RAD_S,
    isolation_db,
    max_tracking_error_rad,
    square_wave_metrics,
)

T = 1e-3
HALF = 180
AMP = math.radians(0.2)


def _square(periods: int = 6) -> np.ndarray:
    n = np.arange(2 * HALF * periods)
    return np.where((n // HALF) % 2 == 0, AMP, -AMP)


def _first_order(ref: np.ndarray, tau_ticks: float) -> np.ndarray:
    out = np.zeros_like(ref)
    a = 1 - math.exp(-1 / tau_ticks)
    for i in range(1, len(ref)):
        out[i] = out[i - 1] + a * (ref[i - 1] - out[i - 1])
    return out


def test_first_order_response_time_and_no_overshoot() -> None:
    ref = _square()
    w = _first_order(ref, tau_ticks=5.0)
    m = square_wave_metrics(ref, w, HALF, T)
    # |w - r| = 2A·exp(-(k-1)/tau) enters the 0.05 °/s band at k-1 = tau·ln(2A/band)
    expected = (math.floor(5.0 * math.log(2 * AMP / RESPONSE_BAND_RAD_S)) + 2) * T
    assert m.response_time_s == pytest.approx(expected, abs=2 * T)
    assert m.overshoot_pct == pytest.approx(0.0, abs=1e-9)
    assert m.steady_state_error_rad_s < 1e-6
    assert m.half_periods == 10


def test_overshoot_and_unsettled_response_are_reported() -> None:
    ref = _square()
    w = ref.copy()
    w[2 * HALF + 3] = ref[2 * HALF + 3] + 0.4 * (2 * AMP)  # a 40 % spike after an edge
    m = square_wave_metrics(ref, w, HALF, T)
    assert m.overshoot_pct == pytest.approx(40.0)
    w2 = ref + 2 * RESPONSE_BAND_RAD_S  # never inside the band
    m2 = square_wave_metrics(ref, w2, HALF, T)
    assert m2.response_time_s is None and "never settled" in m2.reason
    assert m2.as_json()["response_time_ms"] is None
    assert m2.steady_state_error_rad_s == pytest.approx(2 * RESPONSE_BAND_RAD_S)


def test_isolation_and_tracking() -> None:
    assert isolation_db(math.radians(0.125), math.radians(10)) == pytest.approx(-38.06, abs=0.01)
    target = np.linspace(0, 1, 11)
    angle = target.copy()
    angle[2] += 5.0
    angle[8] += 0.5
    assert max_tracking_error_rad(target, angle, settle_ticks=5) == pytest.approx(0.5)
