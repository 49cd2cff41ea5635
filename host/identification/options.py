"""The identification's safe limits and test design (:class:`IdentifyOptions`), the motion
thresholds its tests share, and the error of a test that could not be judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.client import DriveError
from protocol.modes import ControlMode
from protocol.scaling import Scalings

MOTION_THRESHOLD_RAD_S = 5e-4
CONFIRM_TICKS = 50
CONFIRM_DISPLACEMENT_RAD = 5e-5
CONFIRM_SAMPLES = 3
MACRO_CONFIRM_TICKS = 50
"""Macroscopic motion (t_yh) is confirmed when the travel stays beyond the pre-sliding range
for this many ticks and grows meanwhile by MACRO_CONFIRM_GROWTH of the range (at least two
encoder counts)."""
MACRO_CONFIRM_GROWTH = 0.1
F_YH = 0.99
TORQUE, SPEED, DISABLED = int(ControlMode.TORQUE), int(ControlMode.SPEED), int(
    ControlMode.DISABLED)


class AxisTestError(DriveError):
    """The inertia and gyro-lag test (6, 7) could not be judged: the shaft did not slide as
    planned, or the fit found no inertia. The friction identified stands without it; the
    report says why under ``inertia`` and ``gyro``."""


@dataclass
class IdentifyOptions:
    """Safe limits and test design (SI units)."""

    repeats: int = 3
    ramp_rate_nm_s: float = 0.02
    coarse_rate_nm_s: float = 0.1
    preload_rate_nm_s: float = 0.2
    """Ramps must stay slow enough that the elastic pre-sliding speed (ramp / bristle
    stiffness) stays far below the motion threshold: 0.2 N·m/s on 1500 N·m/rad is 1.3e-4 rad/s."""
    max_torque_nm: float = 1.0
    max_speed_rad_s: float = 1.0
    max_travel_rad: float = 1.0
    """No segment moves the axis further than this; sweep directions alternate, so the
    excursion from the start stays within it."""
    stribeck_speeds_rad_s: tuple[float, ...] = tuple(float(v) for v in np.geomspace(4e-4, 0.03, 10))
    linear_speeds_rad_s: tuple[float, ...] = (0.1, 0.2, 0.35, 0.5, 0.7, 1.0)
    linear_from_rad_s: float = 0.08
    segment_s: float = 0.8
    """Shortest sweep segment (s): half of it at least before a point's averaging window,
    half in it."""
    segment_travel_rad: float = 0.006
    """...and the first pass runs each point at least this far (rad): a slow point needs
    travel, not time, for a friction with memory to catch up. 6 mrad is three slip
    distances of a 2 mrad memory; a longer memory shows in the data and is run again
    longer (the first guess only sets how often that happens)."""
    startup_speeds_rad_s: tuple[float, ...] = (0.002, 0.004, 0.008, 0.016)
    presliding_fraction: float = 0.8
    """The pre-sliding test ramps to this fraction of the measured f_max, and back: below
    breakaway, where the bristles hold."""
    presliding_rate_nm_s: float = 0.2
    """...at this rate: quasi-static (the elastic speed rate/stiffness stays far below any
    Stribeck speed), and a 14-bit torque step per 1.2 ms at the reference's scaling."""
    settle_fraction: float = 0.005
    """A sweep point has settled when the relaxation its window's torque still holds (its
    drift, extrapolated with the measured relaxation length) is within this fraction of the
    mean, plus three standard errors..."""
    settle_state_fraction: float = 0.1
    """...and its friction's memory had caught up before the window: the contact state
    within this fraction (in log speed) of its steady value, from the speed step it was
    reached by, at one e-fold per measured relaxation length of travel."""
    max_segment_s: float = 30.0
    """Longest sweep segment (s), re-runs included."""
    sweep_rounds: int = 3
    """Sequences of re-runs at most, after the first pass."""
    steady_tolerance: float = 0.1
    """A sweep point counts when its mean speed is within 10 % of the reference (steady
    sliding); stick-slip points are reported but left out of the fits."""
    steady_torque_spread: float = 0.25
    """...and when the torque's standard deviation over the window is at most this fraction
    of its mean. A loop that rings inside the pre-sliding range can hold the mean speed while
    its torque swings through zero; such a mean is not the friction."""
    stop_window_s: float = 0.005
    """...and when the shaft never stops: its speed, averaged over this window, stays above
    zero throughout. A loop that stick-slips fast can hold the mean speed with a steady torque
    while the shaft sticks and surges; its mean torque is then near the kinetic level, not the
    curve. (Speed that swings while the shaft keeps sliding still averages along the curve.)"""
    min_rise_points: int = 1
    """omega_s is identified only from a curve whose rise was seen: at least this many steady
    points, per direction, standing above the eq 9 line by ``rise_fraction`` of f_max - f_k.
    One is enough, since the breakaway fixes the top of the curve."""
    rise_fraction: float = 0.1
    startup_s: float = 0.8
    """Each start-up step: long enough for the slowest to leave the pre-sliding range (the
    integrator has to reach f_max first) and confirm."""
    fallback_omega_s_rad_s: tuple[float, float] | None = None
    """(cw, ccw) omega_s to use where the sweep cannot identify it, e.g. from a stiffer loop's
    run or the supplier's data; the report marks it "given". None: such a run fails."""
    axis_speeds_rad_s: tuple[float, float] = (0.3, 0.7)
    """The inertia and gyro-lag test's two speeds, low and high (rad/s): far above any
    Stribeck speed, where friction is f_k + m_v·w. Within ``max_speed_rad_s``: both are cut
    in proportion so that the high one is that, the low one never below
    ``linear_from_rad_s``."""
    axis_ramp_s: float = 0.05
    """Each ramp between them (s): 8 rad/s² on the default speeds, steps of acceleration
    at its ends that tell the gyro's lag from its delay..."""
    axis_dwell_s: float = 0.1
    """...and each speed is held this long between them (s), so that a speed loop's ringing
    decays instead of building up from one ramp to the next."""
    axis_cycles: int = 3
    """Steps up and down per direction (fewer when ``max_travel_rad`` asks for it)."""
    gyro_max_delay_samples: int = 5
    """The gyro-lag fit tries delays of 0 to this many samples."""


def parse_omega_s_pair(text: str) -> tuple[float, float]:
    """``RAD_S`` (both directions) or ``CW,CCW`` -> (cw, ccw) in rad/s; ValueError if not
    positive finite numbers."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"omega_s {text!r}: expected RAD_S or CW,CCW (rad/s)") from None
    if len(values) not in (1, 2) or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"omega_s {text!r}: one or two positive speeds in rad/s")
    return (values[0], values[-1])


def limited_speed_q31(scalings: Scalings, options: IdentifyOptions, speed: float) -> int:
    """Speed reference (Q31) within the options' safe speed limit."""
    limit = options.max_speed_rad_s
    return scalings.speed_to_q31(max(-limit, min(limit, speed)))

