"""Critical-proportioning (Ziegler–Nichols ultimate-gain) tuning, as the paper does it on the
platform; plus identification of G_q, the closed speed loop model the feed-forward runs through.

The speed loop runs P-only (every addition off) at a sliding speed well above the Stribeck
region, so friction is nearly constant. The gain is raised until a small disturbance neither
decays nor grows: that is the ultimate gain ``K_u``, and ``T_u`` is the period of the
oscillation. The classic rules give the PID gains (Kp = 0.6 K_u, Ti = T_u/2, Td = T_u/8). The
outer position loop gets the cascade rule (a fifth of the speed loop's bandwidth) or, in
process, the same treatment with the tuned speed loop inside and the P-only rule (0.5 K_u).
Both controllers (PID and FCPID) share these gains.

The method needs only a way to run a speed programme with a given image and see the measured
speed, tick by tick (:class:`Trials`): :func:`critical_proportioning` runs it on any. On a
drive that is its sequencer over the bus (:mod:`host.tune`, ``fcpid tune``); in process it is
the lockstep co-simulation of the image and the platform (:mod:`workbench.cosim_tuning`),
which starts an emulator of its own and is what the bus tuning is checked against.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.image import FeatureFlag
from protocol.modes import ControlMode
from protocol.scaling import Scalings
from protocol.uds import SegmentSpec

SLIDING_SPEED_RAD_S = 0.3
SPEED_BUMP_RAD_S = 0.03
POSITION_STEP_RAD = 2e-4
SETTLE_TICKS = 300
EARLY_WINDOW = (5, 60)
LATE_WINDOW = (200, 300)
SPEED = int(ControlMode.SPEED)


@dataclass(frozen=True)
class UltimateGain:
    """Where the loop sits at the edge of stability: gain (loop units) and period (s)."""

    gain: float
    period_s: float


class Trials(Protocol):
    """Runs a tuning trial: a speed programme from rest, with the image ``params`` build."""

    def run(self, params: ControllerParams, segments: list[SegmentSpec]) -> np.ndarray:
        """The measured speed (rad/s), one entry per tick of ``segments``."""
        ...


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


SUSTAINED_GROWTH = 0.5
"""Growth at or above which an oscillation counts as sustained. Not 1: above K_u a P-only loop
grows into the torque limit and settles in a saturated limit cycle whose late/early ratio
scatters around 1 (0.98–1.02 on a 40 Hz gyro). Near K_u the ratio climbs from under 0.3 to
about 1 within 4 % of gain (22.5 to 23.5 N·m/(rad/s) on the reference), so the threshold moves
K_u by less than that."""


def _growth(deviation: np.ndarray) -> float:
    """RMS deviation long after the disturbance over RMS deviation just after it: small, it
    decays; near or above 1, the oscillation is sustained or growing. The disturbance is ~1000
    gyro noise levels, so noise does not decide. A response of zeros (no valid test at this
    gain, :func:`deviation_after`) counts as decaying."""
    early = _rms(deviation[EARLY_WINDOW[0]:EARLY_WINDOW[1]])
    late = _rms(deviation[LATE_WINDOW[0]:LATE_WINDOW[1]])
    if early == 0.0 and late == 0.0:
        return 0.0
    return late / early if early > 0 else math.inf


def _period(deviation: np.ndarray, period_s: float) -> float:
    x = deviation[EARLY_WINDOW[0]:LATE_WINDOW[1]]
    x = x - np.mean(x)
    crossings = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    if len(crossings) < 2:
        return math.nan
    return float(np.mean(np.diff(crossings))) * period_s


def params_scalings(params: ControllerParams) -> Scalings:
    """The scalings of the image ``params`` build."""
    return build_controller_image(params).header.scalings


def p_only(params: ControllerParams, kp: float) -> ControllerParams:
    """The P-only speed loop of the ultimate-gain search: every addition off, Ki = Kd = 0."""
    return replace(params.with_features(FeatureFlag(0)), kp=kp, ki=0.0, kd=0.0)


def bump_segments(scalings: Scalings, kp: float) -> list[SegmentSpec]:
    """Slide at 0.3 rad/s, bump the reference for one tick, slide on: the disturbance is
    scaled by 1/kp so that the loop's first swing is about the same at every gain."""
    base = scalings.speed_to_q31(SLIDING_SPEED_RAD_S)
    bump = scalings.speed_to_q31(SLIDING_SPEED_RAD_S + SPEED_BUMP_RAD_S / max(kp, 1e-9) * 10)
    return [SegmentSpec(SPEED, SETTLE_TICKS, base), SegmentSpec(SPEED, 1, bump),
            SegmentSpec(SPEED, LATE_WINDOW[1] - 1, base)]


def step_segments(scalings: Scalings) -> list[SegmentSpec]:
    """Slide at 0.3 rad/s, then a 0.03 rad/s step of the reference."""
    base = scalings.speed_to_q31(SLIDING_SPEED_RAD_S)
    step = scalings.speed_to_q31(SLIDING_SPEED_RAD_S + SPEED_BUMP_RAD_S)
    return [SegmentSpec(SPEED, SETTLE_TICKS, base), SegmentSpec(SPEED, LATE_WINDOW[1], step)]


SLIDING_TOLERANCE = 0.1
"""A P-only gain takes part in the search only if its loop slides within this fraction of
SLIDING_SPEED_RAD_S before the bump. Below that the proportional error cannot carry the
friction, the shaft crawls or sticks, and whatever it does is no measure of the loop's
stability margin: such a gain counts as below K_u."""


def deviation_after(measured: np.ndarray) -> np.ndarray:
    """Speed deviation from the steady sliding speed before the disturbance at SETTLE_TICKS;
    all zeros when the loop did not slide near SLIDING_SPEED_RAD_S (SLIDING_TOLERANCE)."""
    steady = float(np.mean(measured[SETTLE_TICKS - 100:SETTLE_TICKS]))
    if abs(steady - SLIDING_SPEED_RAD_S) > SLIDING_TOLERANCE * SLIDING_SPEED_RAD_S:
        return np.zeros(len(measured) - SETTLE_TICKS)
    return measured[SETTLE_TICKS:] - steady


BISECTION_STEPS = 14
"""Bisection steps of the ultimate-gain search after bracketing (each halves log K_u's
interval: 14 pin it far below the 4 % the growth threshold itself allows)."""


def bisect_ultimate(response: Callable[[float], np.ndarray], lo: float, hi: float,
                     period_s: float, ceiling: float,
                     iterations: int = BISECTION_STEPS) -> UltimateGain:
    """Geometric bisection of the gain at which the oscillation neither grows nor decays.

    ``ceiling`` is the largest gain the image can represent; a loop still stable there reports
    the ceiling as its ultimate gain (with period NaN)."""
    while _growth(response(hi)) < SUSTAINED_GROWTH:
        if hi >= ceiling:
            return UltimateGain(ceiling, math.nan)
        lo, hi = hi, min(hi * 2.0, ceiling)
    while _growth(response(lo)) >= SUSTAINED_GROWTH:
        lo, hi = lo / 2.0, lo
        if lo < 1e-6:
            raise RuntimeError("no ultimate gain found: the loop is unstable at any gain")
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        if _growth(response(mid)) >= SUSTAINED_GROWTH:
            hi = mid
        else:
            lo = mid
    k_u = math.sqrt(lo * hi)
    return UltimateGain(k_u, _period(response(k_u), period_s))


def speed_ultimate_on(trials: Trials, params: ControllerParams,
                      iterations: int = BISECTION_STEPS) -> UltimateGain:
    """K_u in N·m/(rad/s) and T_u of the P-only speed loop that ``trials`` runs."""
    ceiling = 250.0 / params.speed_fs_rad_s * params.torque_fs_nm  # Q8.23 range
    scalings = params_scalings(params)
    return bisect_ultimate(
        lambda kp: deviation_after(trials.run(p_only(params, kp), bump_segments(scalings, kp))),
        0.5, 1.0, params.period_s, ceiling, iterations)


def bandwidth_on(trials: Trials, params: ControllerParams) -> float:
    """Bandwidth (Hz) of the tuned PID speed loop (first-order fit: 63 % rise of a small step
    while sliding), the G_q model of Fig. 1b. Identified on the PID baseline, never on FCPID."""
    w = trials.run(params.with_features(FeatureFlag.pid_baseline()),
                   step_segments(params_scalings(params)))
    before = float(np.mean(w[SETTLE_TICKS - 100:SETTLE_TICKS]))
    after = float(np.mean(w[-100:]))
    if abs(after - before) < 0.5 * SPEED_BUMP_RAD_S:
        raise RuntimeError("the tuned speed loop does not follow a step")
    rise = (w[SETTLE_TICKS:] - before) / (after - before)
    # least-squares first-order fit y = 1 - exp(-t/tau): robust to the derivative kick and
    # ringing of the real response, which would fool a threshold or an area method
    t = (np.arange(len(rise)) + 0.5) * params.period_s
    candidates = np.geomspace(params.period_s / 4, 0.2, 400)
    costs = [float(np.sum((rise - (1.0 - np.exp(-t / tau))) ** 2)) for tau in candidates]
    tau = float(candidates[int(np.argmin(costs))])
    return 1.0 / (2.0 * math.pi * tau)


@dataclass(frozen=True)
class TuningResult:
    speed: UltimateGain
    position: UltimateGain
    loop_bandwidth_hz: float
    params: ControllerParams


RULES = {
    "classic": (0.6, 0.5, 0.125),
    "some-overshoot": (0.33, 0.5, 1.0 / 3.0),
    "no-overshoot": (0.2, 0.5, 1.0 / 3.0),
}
"""Ziegler–Nichols family: (Kp/K_u, Ti/T_u, Td/T_u). "classic" is the rough critical-
proportioning rule; "some-overshoot" (the default) is its standard fine-tuned variant."""

DEFAULT_RULE = "some-overshoot"
DERIVATIVE_FILTER_N = 10.0
"""Incomplete derivative (eq 16): T_f = T_d / N, the textbook filter ratio, so the filter keeps
the phase lead the tuned derivative provides up to about N times the derivative corner."""
CASCADE_RATIO = 5.0
"""Position-loop bandwidth = speed-loop bandwidth / this (the usual cascade separation)."""


def pid_from_ultimate(params: ControllerParams, speed: UltimateGain,
                      rule: str = DEFAULT_RULE) -> ControllerParams:
    """``params`` with the speed PID of ``rule`` (ZN, derivative filter T_d/N)."""
    kp_ratio, ti_ratio, td_ratio = RULES[rule]
    kp = kp_ratio * speed.gain
    t_u = speed.period_s if math.isfinite(speed.period_s) else 10 * params.period_s
    t_d = td_ratio * t_u
    return replace(params, kp=kp, ki=kp / (ti_ratio * t_u), kd=kp * t_d,
                   t_f=t_d / DERIVATIVE_FILTER_N)


def cascade_kpos(params: ControllerParams, bandwidth_hz: float) -> float:
    """Position gain (1/s) of the cascade rule: 2π·f_speed/5, within Q0.31 for kpos·T."""
    return min(2.0 * math.pi * bandwidth_hz / CASCADE_RATIO, 0.5 / params.period_s)


def critical_proportioning(trials: Trials, params: ControllerParams,
                           rule: str = DEFAULT_RULE,
                           iterations: int = BISECTION_STEPS) -> TuningResult:
    """The whole tuning on ``trials``: K_u and T_u of the P-only speed loop, the PID of
    ``rule``, G_q's bandwidth from the tuned loop's step, the cascade position gain."""
    if rule not in RULES:
        raise ValueError(f"unknown tuning rule {rule!r} (one of {', '.join(RULES)})")
    speed = speed_ultimate_on(trials, params, iterations)
    tuned = pid_from_ultimate(params, speed, rule)
    bandwidth = bandwidth_on(trials, tuned)
    tuned = replace(tuned, loop_bandwidth_hz=bandwidth)
    tuned = replace(tuned, kpos=cascade_kpos(params, bandwidth))
    return TuningResult(speed, UltimateGain(math.nan, math.nan), bandwidth, tuned)
