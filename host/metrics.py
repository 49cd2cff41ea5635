"""Metrics of the paper's three experiments, computed from recorded series (pure numpy).

Definitions (the experiments and their figures are the paper's §5):

* Square wave (Exp. 1): for every half-period after the first full period, the steady-state
  error is max |w - r| over the second half of that half-period; the response time runs from the
  edge until |w - r| enters 0.05 °/s and stays inside it for the rest of the half-period; the
  overshoot is the peak beyond the new level as a percentage of the step (new minus old
  level). Reported as the worst half-period. A metric that is never reached is None.
* Slope tracking (Exp. 2): a speed is smooth when |theta_r - theta| stays within 10 arcsec after
  the initial transient.
* Isolation (Exp. 3): 20·log10(max |inertial angle| / base amplitude) after settling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ARCSEC = math.radians(1.0 / 3600.0)
RESPONSE_BAND_RAD_S = math.radians(0.05)
SMOOTH_LIMIT_RAD = 10.0 * ARCSEC


@dataclass(frozen=True)
class SquareWaveMetrics:
    steady_state_error_rad_s: float
    response_time_s: float | None
    overshoot_pct: float
    half_periods: int
    reason: str = ""

    def as_json(self) -> dict:
        return {
            "steady_state_error_deg_s": math.degrees(self.steady_state_error_rad_s),
            "response_time_ms": None if self.response_time_s is None
            else self.response_time_s * 1e3,
            "overshoot_pct": self.overshoot_pct,
            **({"response_time_reason": self.reason} if self.reason else {}),
        }


def square_wave_metrics(reference: np.ndarray, speed: np.ndarray, half_period_ticks: int,
                        period_s: float, skip_half_periods: int = 2) -> SquareWaveMetrics:
    """Exp. 1 metrics from per-tick reference and measured speed (rad/s)."""
    n_half = len(reference) // half_period_ticks
    sse, overshoot, responses = 0.0, 0.0, []
    never = 0
    for k in range(skip_half_periods, n_half):
        a, b = k * half_period_ticks, (k + 1) * half_period_ticks
        r = reference[a:b]
        w = speed[a:b]
        err = w - r
        sse = max(sse, float(np.max(np.abs(err[half_period_ticks // 2:]))))
        new, old = float(r[0]), float(reference[a - 1])
        step = new - old
        if step != 0.0:
            beyond = (w - new) * math.copysign(1.0, step)
            overshoot = max(overshoot, float(np.max(beyond)) / abs(step) * 100.0)
        outside = np.nonzero(np.abs(err) > RESPONSE_BAND_RAD_S)[0]
        if len(outside) == 0:
            responses.append(0.0)
        elif outside[-1] == len(err) - 1:
            never += 1
        else:
            responses.append((outside[-1] + 1) * period_s)
    measured = n_half - skip_half_periods
    if never or not responses:
        return SquareWaveMetrics(sse, None, overshoot, measured,
                                 f"never settled inside ±0.05 °/s in {never} of {measured} "
                                 "half-periods")
    return SquareWaveMetrics(sse, max(responses), overshoot, measured)


def max_tracking_error_rad(target: np.ndarray, angle: np.ndarray, settle_ticks: int) -> float:
    """Max |target - angle| after ``settle_ticks`` (rad)."""
    return float(np.max(np.abs(target[settle_ticks:] - angle[settle_ticks:])))


def isolation_db(max_error_rad: float, base_amplitude_rad: float) -> float:
    """Disturbance isolation in dB (negative: the error is smaller than the base motion)."""
    return 20.0 * math.log10(max_error_rad / base_amplitude_rad)
