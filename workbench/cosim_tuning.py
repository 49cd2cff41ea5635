"""Critical-proportioning tuning in process (:func:`host.tuning.critical_proportioning` on
the lockstep co-simulation of the image and a platform, an emulator of its own and fresh at
rest for every trial): what ``fcpid tune`` on the embedded emulator and the campaigns run,
and what the bus tuning is checked against."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from firmware_sim.cosim import CoSimulation
from firmware_sim.platform.config import PlatformConfig
from host.image_builder import build_controller_image
from host.params import ControllerParams
from host.tuning import (
    DEFAULT_RULE,
    LATE_WINDOW,
    POSITION_STEP_RAD,
    SETTLE_TICKS,
    SLIDING_SPEED_RAD_S,
    TuningResult,
    UltimateGain,
    bandwidth_on,
    bisect_ultimate,
    bump_segments,
    critical_proportioning,
    deviation_after,
    p_only,
    params_scalings,
    speed_ultimate_on,
)
from protocol.image import FeatureFlag
from protocol.modes import ControlMode
from protocol.uds import SegmentSpec


class CoSimTrials:
    """Trials on the image and ``platform`` in lockstep (an emulator of its own, fresh and at
    rest for every trial)."""

    def __init__(self, platform: PlatformConfig) -> None:
        self.platform = platform

    def run(self, params: ControllerParams, segments: list[SegmentSpec]) -> np.ndarray:
        references = [(s.mode, s.start) for s in segments for _ in range(s.duration_ticks)]
        trace = CoSimulation(build_controller_image(params), self.platform).run(
            len(references), lambda n: (*references[n], 0))
        return trace["gyro_rad_s"]


def _speed_loop_response(params: ControllerParams, platform: PlatformConfig,
                         kp: float) -> np.ndarray:
    """Speed deviation after a one-tick reference bump, P-only loop sliding at 0.3 rad/s."""
    segments = bump_segments(params_scalings(params), kp)
    return deviation_after(CoSimTrials(platform).run(p_only(params, kp), segments))


def _position_loop_response(params: ControllerParams, platform: PlatformConfig,
                            kpos: float) -> np.ndarray:
    """Position error after a small target step, P-only position loop around the speed loop."""
    trial = replace(params.with_features(FeatureFlag(0)), kpos=kpos)
    image = build_controller_image(trial)
    s = image.header.scalings
    v = s.speed_to_q31(SLIDING_SPEED_RAD_S)
    step = s.angle_to_units(POSITION_STEP_RAD)
    sim = CoSimulation(image, platform)
    mode = int(ControlMode.POSITION)
    trace = sim.run(SETTLE_TICKS + LATE_WINDOW[1], lambda n: (
        mode, v, v * n + (step if n >= SETTLE_TICKS else 0)))
    target = s.speed_from_q31(v) * trace["t_s"] + np.where(
        np.arange(len(trace)) >= SETTLE_TICKS, s.angle_from_units(step), 0.0)
    err = (trace["inertial_angle_rad"] - target)[SETTLE_TICKS:]
    return err - float(np.mean(err[-50:]))


def speed_loop_ultimate(params: ControllerParams, platform: PlatformConfig) -> UltimateGain:
    """K_u in N·m/(rad/s) and T_u of the P-only speed loop on ``platform`` (in process)."""
    return speed_ultimate_on(CoSimTrials(platform), params)


def position_loop_ultimate(params: ControllerParams, platform: PlatformConfig) -> UltimateGain:
    """K_u in 1/s and T_u of the P-only position loop around the tuned speed loop."""
    ceiling = 0.5 / params.period_s  # kpos·T must stay well inside Q0.31
    return bisect_ultimate(lambda k: _position_loop_response(params, platform, k),
                            1.0, 20.0, params.period_s, ceiling)


def closed_loop_bandwidth_hz(params: ControllerParams, platform: PlatformConfig) -> float:
    """:func:`bandwidth_on` in process."""
    return bandwidth_on(CoSimTrials(platform), params)


def ziegler_nichols(params: ControllerParams, platform: PlatformConfig,
                    rule: str = DEFAULT_RULE, position_rule: str = "cascade") -> TuningResult:
    """:func:`critical_proportioning` in process, on ``platform`` with its base still.

    ``position_rule``: "cascade" sets kpos = 2π·f_speed/5 from the identified speed-loop
    bandwidth; "zn" uses the ZN P rule (0.5·K_u) on the outer loop.
    """
    still = platform.with_base("none")
    result = critical_proportioning(CoSimTrials(still), params, rule)
    if position_rule != "zn":
        return result
    position = position_loop_ultimate(result.params, still)
    return replace(result, position=position,
                   params=replace(result.params, kpos=0.5 * position.gain))
