"""Benchmarks gathered by ``fcpid bench`` (wall-clock speed of this Python image; not tests)."""

from __future__ import annotations

import math
import platform
import random
import time
from collections.abc import Callable
from typing import Any

from firmware_sim.controller import FcpidController
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.image import FeatureFlag
from protocol.modes import ControlMode

SQUARE_AMPLITUDE_RAD_S = math.radians(0.2)
SQUARE_HALF_PERIOD_TICKS = 180


def square_wave_inputs(params: ControllerParams, ticks: int,
                       seed: int = 1) -> list[tuple[int, int]]:
    """(gyro_q31, ref_q31) pairs: the paper's ±0.2 °/s, 360 ms square wave with a noisy gyro."""
    image = build_controller_image(params)
    s = image.header.scalings
    amp = s.speed_to_q31(SQUARE_AMPLITUDE_RAD_S)
    rng = random.Random(seed)
    out = []
    for n in range(ticks):
        ref = amp if (n // SQUARE_HALF_PERIOD_TICKS) % 2 == 0 else -amp
        gyro = s.speed_to_q31(s.speed_from_q31(ref) * 0.9 + rng.gauss(0.0, 5e-4))
        out.append((gyro, ref))
    return out


def controller_ticks_per_second(params: ControllerParams, features: FeatureFlag,
                                ticks: int = 200_000, repeats: int = 3) -> float:
    """Best-of-``repeats`` rate of the controller tick alone (inputs precomputed)."""
    image = build_controller_image(params.with_features(features))
    inputs = square_wave_inputs(params, ticks)
    mode = int(ControlMode.SPEED)
    best = math.inf
    for _ in range(repeats):
        ctl = FcpidController(image)
        tick = ctl.tick
        start = time.perf_counter()
        for gyro, ref in inputs:
            tick(gyro, mode, ref)
        best = min(best, time.perf_counter() - start)
    return ticks / best


def cosim_realtime_factor(params: ControllerParams, ticks: int) -> dict[str, Any]:
    """Plant plus FCPID tick in-process at 1 kHz (square wave, not recording): × real time."""
    from firmware_sim.cosim import CoSimulation
    from firmware_sim.platform.config import reference_platform

    image = build_controller_image(params.with_features(FeatureFlag.fcpid()))
    platform = reference_platform().with_base("none")
    s = image.header.scalings
    amp = s.speed_to_q31(SQUARE_AMPLITUDE_RAD_S)
    mode = int(ControlMode.SPEED)
    half = SQUARE_HALF_PERIOD_TICKS
    best = math.inf
    for _ in range(2):
        sim = CoSimulation(image, platform)
        start = time.perf_counter()
        sim.run(ticks, lambda n: (mode, amp if (n // half) % 2 == 0 else -amp, 0), record=False)
        best = min(best, time.perf_counter() - start)
    return {"ticks": ticks, "sub_steps": platform.axis.sub_steps,
            "realtime_factor": ticks * s.period_s / best}


def run_benchmarks(params: ControllerParams, ticks: int,
                   progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every benchmark figure of the project, as one JSON-ready document."""
    results: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "ticks": ticks,
        "controller_ticks_per_s": {},
    }
    for name, features in (("fcpid", FeatureFlag.fcpid()), ("pid", FeatureFlag.pid_baseline())):
        if progress:
            progress(f"controller tick ({name})")
        results["controller_ticks_per_s"][name] = controller_ticks_per_second(
            params, features, ticks)
    if progress:
        progress("co-simulation")
    results["cosim"] = cosim_realtime_factor(params, max(ticks // 4, 1000))
    return results
