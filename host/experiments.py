"""The paper's three experiments (§5) as drive-side sequences, with their metrics.

Each experiment is a segment list the drive's sequencer runs tick-exactly; a runner from
:mod:`host.sequence` executes it (over the bus, or directly in the co-simulation) and returns
telemetry and the emulator's true inertial angle. Metric definitions are in
:mod:`host.metrics`.

Exp. 3's feed-forward speed: friction acts on the speed relative to the base, so with
``BASE_RELATIVE`` in the image the feed-forward runs on ``r - w_b``, where the drive estimates
the base rate ``w_b`` as gyro minus encoder rate (:mod:`firmware_sim.sensing`). With the
reference 0 that is ``-w_b``: the friction the base drags the payload with.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from host.metrics import (
    ARCSEC,
    SMOOTH_LIMIT_RAD,
    SquareWaveMetrics,
    isolation_db,
    max_tracking_error_rad,
    square_wave_metrics,
)
from host.sequence import RunTrace
from protocol.modes import ControlMode
from protocol.scaling import Scalings
from protocol.uds import SegmentSpec

SQUARE_AMPLITUDE_DEG_S = 0.2
SQUARE_PERIOD_S = 0.360
SQUARE_PERIODS = 6
"""The first period is excluded from the metrics: five are measured."""
RAMP_DURATION_S = 6.0
RAMP_SETTLE_S = 2.0
RAMP_SEARCH_DEG_S = (0.001, 0.1)
RAMP_RESOLUTION = 0.05
ISOLATION_SETTLE_S = 2.0
ISOLATION_PERIODS = 5
ISOLATION_BASE_HZ = 1.0
"""Used only to size the run: the measured window is ISOLATION_PERIODS of the base motion."""

SPEED, POSITION = int(ControlMode.SPEED), int(ControlMode.POSITION)


class Runner(Protocol):
    period_s: float

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace: ...


# -- Exp. 1 --------------------------------------------------------------------------------
def square_segments(scalings: Scalings, periods: int = SQUARE_PERIODS) -> tuple[list[SegmentSpec],
                                                                                 int]:
    """±0.2 °/s speed square wave, 360 ms period: (segments, half-period in ticks)."""
    half = scalings.ticks(SQUARE_PERIOD_S / 2)
    amp = scalings.speed_to_q31(math.radians(SQUARE_AMPLITUDE_DEG_S))
    return [SegmentSpec(SPEED, half, amp if k % 2 == 0 else -amp) for k in range(2 * periods)
            ], half


def square_wave(runner: Runner, scalings: Scalings, periods: int = SQUARE_PERIODS
                ) -> tuple[SquareWaveMetrics, RunTrace]:
    """Exp. 1 on a still base: metrics from the reference and the measured (gyro) speed."""
    segments, half = square_segments(scalings, periods)
    run = runner.run(segments)
    return square_wave_metrics(run.reference_rad_s, run.measured_rad_s, half,
                               scalings.period_s), run


# -- Exp. 2 --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RampResult:
    speed_rad_s: float
    max_error_rad: float
    run: RunTrace = field(repr=False)

    @property
    def smooth(self) -> bool:
        return self.max_error_rad <= SMOOTH_LIMIT_RAD

    @property
    def target_rad(self) -> np.ndarray:
        return self.speed_rad_s * self.run.t_s


def ramp(runner: Runner, scalings: Scalings, speed_rad_s: float,
         duration_s: float = RAMP_DURATION_S) -> RampResult:
    """Exp. 2 at one speed: position ramp theta_r = v·t on a still base (true angle)."""
    v = scalings.speed_to_q31(speed_rad_s)
    run = runner.run([SegmentSpec(POSITION, scalings.ticks(duration_s), v)])
    if run.inertial_angle_rad is None:
        raise ValueError("slope tracking needs the true angle (the emulator's rig)")
    speed = scalings.speed_from_q31(v)
    err = max_tracking_error_rad(speed * run.t_s, run.inertial_angle_rad,
                                 scalings.ticks(RAMP_SETTLE_S))
    return RampResult(speed, err, run)


@dataclass
class SmoothSpeedSearch:
    """Result of the search: the lowest smooth speed (°/s) or None with a reason, and every
    ramp tried (speed °/s -> max error arcsec)."""

    lowest_deg_s: float | None
    reason: str
    tried: dict[float, float]
    runs: dict[float, RampResult] = field(default_factory=dict, repr=False)

    @property
    def rough_deg_s(self) -> list[float]:
        """The speeds tried whose tracking was not smooth, ascending."""
        return sorted(v for v, run in self.runs.items() if not run.smooth)


RAMP_LADDER_POINTS = 5
"""Speeds of the downward ladder, log-spaced from the ceiling to the floor inclusive."""


def lowest_smooth_speed(runner: Runner, scalings: Scalings,
                        lo_deg_s: float = RAMP_SEARCH_DEG_S[0],
                        hi_deg_s: float = RAMP_SEARCH_DEG_S[1],
                        resolution: float = RAMP_RESOLUTION,
                        duration_s: float = RAMP_DURATION_S,
                        on_try: Callable[[float], None] | None = None) -> SmoothSpeedSearch:
    """Exp. 2 as the paper runs it, lowering the slope until tracking is no longer smooth.

    A ladder of RAMP_LADDER_POINTS speeds from ``hi`` down to ``lo`` finds the first rough
    speed; a bisection on log v between it and the smooth rung above refines the boundary to
    ``resolution`` (5 %). Speeds below the first rough one do not count: on some plants
    smoothness is not monotonic in speed (creep within the pre-sliding range is smooth again
    below a stick-slip band), and the figure is the speed *down to which* tracking stays
    smooth. ``on_try(v_deg_s)`` is told each speed before it runs."""
    search = SmoothSpeedSearch(None, "", {})

    def smooth(v_deg_s: float) -> bool:
        if on_try is not None:
            on_try(v_deg_s)
        result = ramp(runner, scalings, math.radians(v_deg_s), duration_s)
        search.tried[v_deg_s] = result.max_error_rad / ARCSEC
        search.runs[v_deg_s] = result
        return result.smooth

    ladder = np.geomspace(hi_deg_s, lo_deg_s, RAMP_LADDER_POINTS)
    smooth_above = None
    for rung in (float(v) for v in ladder):
        if not smooth(rung):
            break
        smooth_above = rung
    else:
        search.lowest_deg_s = lo_deg_s
        search.reason = f"smooth already at the search floor {lo_deg_s} °/s"
        return search
    if smooth_above is None:
        search.reason = f"not smooth even at {hi_deg_s} °/s"
        return search
    lo, hi = rung, smooth_above
    while hi / lo > 1.0 + resolution:
        mid = math.sqrt(lo * hi)
        if smooth(mid):
            hi = mid
        else:
            lo = mid
    search.lowest_deg_s = hi
    return search


# -- Exp. 3 --------------------------------------------------------------------------------
@dataclass(frozen=True)
class IsolationResult:
    max_error_rad: float
    base_amplitude_rad: float
    isolation_db: float
    settle_ticks: int
    run: RunTrace = field(repr=False)


def isolation(runner: Runner, scalings: Scalings, base_hz: float = ISOLATION_BASE_HZ,
              periods: int = ISOLATION_PERIODS) -> IsolationResult:
    """Exp. 3: hold inertial position 0 while the base moves (the platform's configured
    motion, 10° at 1 Hz by default); the base amplitude is measured from the rig's base angle."""
    settle = scalings.ticks(ISOLATION_SETTLE_S)
    ticks = settle + scalings.ticks(periods / base_hz)
    run = runner.run([SegmentSpec(POSITION, ticks, 0)], base_motion=True)
    if run.inertial_angle_rad is None or run.base_angle_rad is None:
        raise ValueError("disturbance isolation needs the true angle (the emulator's rig)")
    base = run.base_angle_rad[settle:]
    amplitude = 0.5 * float(np.max(base) - np.min(base))
    if amplitude <= 0.0:
        raise ValueError("the base did not move: the platform has no base motion configured")
    err = float(np.max(np.abs(run.inertial_angle_rad[settle:])))
    return IsolationResult(err, amplitude, isolation_db(err, amplitude), settle, run)
