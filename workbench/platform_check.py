"""``fcpid platform check``: the emulator's self-characterisation against its configured truth.

* steady-state friction vs relative speed, both directions, 1e-4 rad/s to the base rate
  (the plant's own friction element, sliding at an imposed speed until steady);
* breakaway under a slow open-loop torque ramp (full dynamic plant, still base): the largest
  friction torque the shaft meets before it slides away (to twice the Stribeck speed). At a
  slow ramp the friction carries the applied torque until it breaks away, then falls along
  the Stribeck curve. No travel or speed threshold decides it: where much of the deflection
  is plastic the bristles creep well beyond twice f_max/sigma_0 before breakaway (at
  0.01 N·m/s, at up to 1e-4 rad/s), which on a low-Stribeck axis is already a fifth of
  omega_s;
* pre-sliding displacement at 25, 50 and 75 % of f_max (slow ramp, then held; full plant);
* frictional memory: after a small speed step the friction relaxes to its new steady value
  exponentially in travel; the relaxation length is fitted and compared with the slip
  distance (the plant's friction element at imposed speeds);
* open-loop torque step: acceleration against (T - f_k)/J.

The checks, with the limits a platform must meet (``checks`` in the JSON; ``fcpid platform
check`` exits 1 when one fails): steady state within 0.5 % of eq 7, breakaway within 3 % of
f_max, memory relaxation length within 25 % of the slip distance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from host.design import stribeck_magnitude

PERIOD_S = 1e-3
STEADY_POINTS = 25
RAMP_RATE_NM_S = 0.01
"""Slow enough that plastic creep near f_max stays far below the Stribeck speed."""
STEP_TORQUE_NM = 0.6
STEP_DURATION_S = 0.2
STEADY_LIMIT = 0.005
BREAKAWAY_LIMIT = 0.03
MEMORY_LIMIT = 0.25
MEMORY_STEP = 1.25
"""The memory check's speed step: from omega_s to 1.25 omega_s (small, so the relaxation is
the aging law's linear one, exponential in travel with length L)."""
MEMORY_FIT_RAD = (0.3, 2.5)
"""...fitted between these multiples of L of travel: after the bristle's own transient
(g/sigma_0 of travel), while the remaining deviation still stands far above rounding."""


def _configured(cfg: PlatformConfig, direction: str, speed: float) -> float:
    """The configured steady-state friction at ``speed`` (rad/s, >= 0): eq 7 scaled by the
    drift factor, N·m."""
    return cfg.friction.drift * stribeck_magnitude(getattr(cfg.friction, direction), speed)


def base_rate_rad_s(cfg: PlatformConfig) -> float:
    """Peak base rate of the configured sine (10° at 1 Hz: 1.1 rad/s), the sweep's top."""
    return math.radians(cfg.base.amplitude_deg) * 2 * math.pi * cfg.base.frequency_hz or 1.0


def steady_state(cfg: PlatformConfig) -> dict[str, dict[str, list[float] | float]]:
    plant = AxisPlant(cfg.with_base("none"), PERIOD_S)
    speeds = np.geomspace(1e-4, base_rate_rad_s(cfg), STEADY_POINTS)
    out: dict[str, dict[str, Any]] = {}
    for direction, sign in (("cw", 1.0), ("ccw", -1.0)):
        measured, configured = [], []
        for v in speeds:
            # settle for many bristle time constants g/(sigma0·v), and for many slip distances
            # of frictional memory, plus a floor
            slip = max(cfg.memory.slip_distance_cw_rad, cfg.memory.slip_distance_ccw_rad)
            settle = max(0.2, 20.0 * 0.5 / (cfg.presliding.stiffness_nm_per_rad * v),
                         20.0 * slip / v)
            measured.append(abs(plant.steady_friction_at(sign * float(v), settle)))
            configured.append(_configured(cfg, direction, float(v)))
        errors = [abs(m - c) / c for m, c in zip(measured, configured, strict=True)]
        out[direction] = {"speed_rad_s": [float(v) for v in speeds], "friction_nm": measured,
                          "configured_nm": configured, "max_relative_error": max(errors)}
    return out


def breakaway(cfg: PlatformConfig, sign: float) -> float:
    """The largest friction (N·m, magnitude) before a slow ramp makes the shaft slide away
    (module docstring)."""
    plant = AxisPlant(cfg.with_base("none"), PERIOD_S)
    f = cfg.friction.cw if sign > 0 else cfg.friction.ccw
    limit = 2.0 * f.f_max * cfg.friction.drift
    t, peak = 0.0, 0.0
    while True:
        torque = RAMP_RATE_NM_S * t
        if torque > limit:
            raise RuntimeError("no breakaway below twice f_max")
        plant.set_torque_command(sign * torque)
        plant.advance(PERIOD_S)
        t += PERIOD_S
        peak = max(peak, plant.friction_nm * sign)
        if plant.relative_speed * sign > 2.0 * f.omega_s:
            return peak


def presliding(cfg: PlatformConfig) -> list[dict[str, float]]:
    out = []
    for fraction in (0.25, 0.5, 0.75):
        plant = AxisPlant(cfg.with_base("none"), PERIOD_S)
        torque = fraction * cfg.friction.cw.f_max * cfg.friction.drift
        # ramp slowly (a step would ring the bristle mode past the Stribeck speed), then hold
        ramp_ticks = 1000
        for i in range(1, ramp_ticks + 1):
            plant.set_torque_command(torque * i / ramp_ticks)
            plant.advance(PERIOD_S)
        plant.advance(0.1)
        out.append({"torque_nm": torque, "displacement_rad": plant.relative_angle(),
                    "elastic_estimate_rad": torque / cfg.presliding.stiffness_nm_per_rad})
    return out


def memory_relaxation(cfg: PlatformConfig) -> dict[str, dict[str, float | None]]:
    """Per direction: the configured slip distance and the relaxation length (rad) of the
    friction after a speed step from omega_s to MEMORY_STEP·omega_s, fitted as an exponential
    in travel (None without memory)."""
    plant = AxisPlant(cfg.with_base("none"), PERIOD_S)
    out: dict[str, dict[str, float | None]] = {}
    for direction, sign in (("cw", 1.0), ("ccw", -1.0)):
        slip = getattr(cfg.memory, f"slip_distance_{direction}_rad")
        if slip <= 0.0:
            out[direction] = {"slip_distance_rad": 0.0, "relaxation_rad": None}
            continue
        w_s = getattr(cfg.friction, direction).omega_s
        v1, v2 = sign * w_s, sign * MEMORY_STEP * w_s
        h = plant.h_max
        z, age, t, x = 0.0, math.inf, 0.0, 0.0
        for _ in range(math.ceil(40.0 * slip / w_s / h)):
            z, age, _ = plant.friction_step(v1, z, age, h, x, t)
        steady = _configured(cfg, direction, abs(v2))
        travel, deviation = [], []
        for _ in range(math.ceil(MEMORY_FIT_RAD[1] * slip / abs(v2) / h)):
            z, age, f = plant.friction_step(v2, z, age, h, x, t)
            x += abs(v2) * h
            t += h
            travel.append(x)
            deviation.append(abs(f) - steady)
        travel_a, dev = np.array(travel), np.abs(np.array(deviation))
        fit = (travel_a >= MEMORY_FIT_RAD[0] * slip) & (dev > 0.0)
        slope = float(np.polyfit(travel_a[fit], np.log(dev[fit]), 1)[0])
        out[direction] = {"slip_distance_rad": slip,
                          "relaxation_rad": -1.0 / slope if slope < 0 else None}
    return out


def checks(report: dict[str, Any]) -> dict[str, Any]:
    """The pass/fail of each check against its limit (module docstring)."""
    steady = max(report["steady_state"][d]["max_relative_error"] for d in ("cw", "ccw"))
    breakaway = max(report["breakaway_relative_error"].values())
    memory_errors = []
    for entry in report["memory"].values():
        if entry["slip_distance_rad"] > 0.0:
            r = entry["relaxation_rad"]
            memory_errors.append(math.inf if r is None else
                                 abs(r / entry["slip_distance_rad"] - 1.0))
    memory = max(memory_errors) if memory_errors else None
    out = {
        "steady_state": {"worst_relative_error": steady, "limit": STEADY_LIMIT,
                         "passed": steady <= STEADY_LIMIT},
        "breakaway": {"worst_relative_error": breakaway, "limit": BREAKAWAY_LIMIT,
                      "passed": breakaway <= BREAKAWAY_LIMIT},
        "memory": {"worst_relative_error": memory, "limit": MEMORY_LIMIT,
                   "passed": memory is None or memory <= MEMORY_LIMIT,
                   "configured": memory is not None},
    }
    out["passed"] = all(c["passed"] for c in out.values())
    return out


def open_loop_step(cfg: PlatformConfig) -> dict[str, float]:
    plant = AxisPlant(cfg.with_base("none"), PERIOD_S)
    plant.set_torque_command(STEP_TORQUE_NM)
    plant.advance(STEP_DURATION_S)
    inertia = cfg.axis.load_inertia_kg_m2 + cfg.axis.motor_inertia_kg_m2
    expected = (STEP_TORQUE_NM - cfg.friction.cw.f_k * cfg.friction.drift) / inertia
    return {"torque_nm": STEP_TORQUE_NM, "duration_s": STEP_DURATION_S,
            "mean_acceleration_rad_s2": plant.w_l / STEP_DURATION_S,
            "coulomb_estimate_rad_s2": expected}


def platform_check(cfg: PlatformConfig,
                   progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every self-characterisation, as one JSON-ready document (SI units, magnitudes)."""
    def step(name: str) -> None:
        if progress:
            progress(name)

    step("steady-state friction")
    steady = steady_state(cfg)
    step("breakaway")
    measured = {"cw": breakaway(cfg, 1.0), "ccw": breakaway(cfg, -1.0)}
    configured = {"cw": cfg.friction.cw.f_max * cfg.friction.drift,
                  "ccw": cfg.friction.ccw.f_max * cfg.friction.drift}
    step("pre-sliding")
    pre = presliding(cfg)
    step("frictional memory")
    memory = memory_relaxation(cfg)
    step("open-loop step")
    ol = open_loop_step(cfg)
    report = {
        "steady_state": steady,
        "breakaway_nm": measured,
        "breakaway_configured_nm": configured,
        "breakaway_relative_error": {k: abs(measured[k] - configured[k]) / configured[k]
                                     for k in measured},
        "presliding": pre,
        "memory": memory,
        "open_loop_step": ol,
    }
    report["checks"] = checks(report)
    return report
