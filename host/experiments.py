"""The paper's three experiments run on the embedded co-simulation (virtual time).

These run the controller image and the emulator directly in one process: the reference path
used for calibration and batch studies. Metrics are in :mod:`host.metrics`; true angles come
from the emulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.cosim import CoSimulation, Trace
from firmware_sim.platform.config import PlatformConfig
from host.metrics import (
    SMOOTH_LIMIT_RAD,
    SquareWaveMetrics,
    isolation_db,
    max_tracking_error_rad,
    square_wave_metrics,
)
from protocol.image import ControllerImage
from protocol.modes import ControlMode

SQUARE_AMPLITUDE_DEG_S = 0.2
SQUARE_PERIOD_S = 0.360
RAMP_DURATION_S = 6.0
RAMP_SETTLE_S = 2.0
ISOLATION_SETTLE_S = 2.0
ISOLATION_PERIODS = 5


def square_wave(image: ControllerImage, platform: PlatformConfig, periods: int = 6
                ) -> tuple[SquareWaveMetrics, Trace]:
    """Exp. 1: ±0.2 °/s speed square wave, 360 ms period, still base."""
    s = image.header.scalings
    half = round(SQUARE_PERIOD_S / 2 / s.period_s)
    amp = s.speed_to_q31(math.radians(SQUARE_AMPLITUDE_DEG_S))
    speed = int(ControlMode.SPEED)
    sim = CoSimulation(image, platform.with_base("none"))
    trace = sim.run(2 * half * periods, lambda n: (speed, amp if (n // half) % 2 == 0 else -amp, 0))
    metrics = square_wave_metrics(trace["r_rad_s"], trace["gyro_rad_s"], half, s.period_s)
    return metrics, trace


@dataclass(frozen=True)
class RampResult:
    speed_rad_s: float
    max_error_rad: float
    trace: Trace

    @property
    def smooth(self) -> bool:
        return self.max_error_rad <= SMOOTH_LIMIT_RAD


def ramp(image: ControllerImage, platform: PlatformConfig, speed_rad_s: float,
         duration_s: float = RAMP_DURATION_S) -> RampResult:
    """Exp. 2 at one speed: position ramp theta_r = v·t (with v as speed feed-forward)."""
    s = image.header.scalings
    v = s.speed_to_q31(speed_rad_s)
    position = int(ControlMode.POSITION)
    sim = CoSimulation(image, platform.with_base("none"))
    trace = sim.run(round(duration_s / s.period_s), lambda n: (position, v, v * n))
    target = s.speed_from_q31(v) * trace["t_s"]
    err = max_tracking_error_rad(target, trace["inertial_angle_rad"],
                                 round(RAMP_SETTLE_S / s.period_s))
    return RampResult(speed_rad_s, err, trace)


def lowest_smooth_speed(image: ControllerImage, platform: PlatformConfig,
                        lo_deg_s: float = 0.001, hi_deg_s: float = 0.1,
                        resolution: float = 0.05) -> tuple[float | None, str]:
    """Exp. 2: bisection on log v for the lowest smooth speed (deg/s), with a reason if none."""
    if ramp(image, platform, math.radians(lo_deg_s)).smooth:
        return lo_deg_s, f"smooth already at the search floor {lo_deg_s} °/s"
    if not ramp(image, platform, math.radians(hi_deg_s)).smooth:
        return None, f"not smooth even at {hi_deg_s} °/s"
    while hi_deg_s / lo_deg_s > 1.0 + resolution:
        mid = math.sqrt(lo_deg_s * hi_deg_s)
        if ramp(image, platform, math.radians(mid)).smooth:
            hi_deg_s = mid
        else:
            lo_deg_s = mid
    return hi_deg_s, ""


@dataclass(frozen=True)
class IsolationResult:
    max_error_rad: float
    isolation_db: float
    trace: Trace


def isolation(image: ControllerImage, platform: PlatformConfig) -> IsolationResult:
    """Exp. 3: hold inertial position 0 while the base moves (default 10° at 1 Hz)."""
    s = image.header.scalings
    cfg = platform if platform.base.motion != "none" else platform.with_base("sine")
    period = 1.0 / cfg.base.frequency_hz
    ticks = round((ISOLATION_SETTLE_S + ISOLATION_PERIODS * period) / s.period_s)
    position = int(ControlMode.POSITION)
    sim = CoSimulation(image, cfg)
    trace = sim.run(ticks, lambda n: (position, 0, 0))
    settle = round(ISOLATION_SETTLE_S / s.period_s)
    err = float(abs(trace["inertial_angle_rad"][settle:]).max())
    return IsolationResult(err, isolation_db(err, math.radians(cfg.base.amplitude_deg)), trace)
