"""A platform file's own friction, pre-sliding, memory, inertia and gyro: what an
identification on the emulator is checked against (``report.json``'s ``truth``)."""

from __future__ import annotations

from typing import Any

from firmware_sim.platform.config import PlatformConfig


def friction_truth(platform: PlatformConfig) -> dict[str, dict[str, float]]:
    """The emulator's configured friction (drift applied), as identification reports it."""
    f = platform.friction
    return {d: {k: getattr(getattr(f, d), k) * (f.drift if k != "omega_s" else 1.0)
                for k in ("f_max", "f_k", "omega_s", "m_v")} for d in ("cw", "ccw")}


def presliding_truth(platform: PlatformConfig) -> dict[str, dict[str, float]]:
    """The emulator's configured pre-sliding and memory, as identification reports them:
    the bristle stiffness, its deflection at breakaway f_max/stiffness (drift applied) and the
    memory's slip distance, per direction."""
    stiffness = platform.presliding.stiffness_nm_per_rad
    friction = friction_truth(platform)
    memory = platform.memory
    return {d: {"stiffness_nm_per_rad": stiffness,
                "range_rad": friction[d]["f_max"] / stiffness,
                "memory_slip_rad": getattr(memory, f"slip_distance_{d}_rad")}
            for d in ("cw", "ccw")}


def axis_truth(platform: PlatformConfig) -> dict[str, float]:
    """The emulator's configured inertia and gyro lag, as identification reports them: the
    whole inertia (shaft and payload: what the torque moves at low frequency), the gyro's
    bandwidth and delay, and the current loop's bandwidth beside them."""
    axis = platform.axis
    return {"inertia_kg_m2": axis.load_inertia_kg_m2 + axis.motor_inertia_kg_m2,
            "gyro_bandwidth_hz": platform.gyro.bandwidth_hz,
            "gyro_delay_samples": platform.gyro.delay_samples,
            "motor_bandwidth_hz": platform.motor.current_bandwidth_hz}


def identification_truth(platform: PlatformConfig) -> dict[str, Any]:
    """What ``report.json`` holds as ``truth`` on an emulator: the friction per direction,
    the pre-sliding and memory under ``presliding``, the inertia and gyro lag under
    ``axis``."""
    return {**friction_truth(platform), "presliding": presliding_truth(platform),
            "axis": axis_truth(platform)}
