"""Platform TOML: every parameter of the emulated axis, with defaults and their rationale.

The defaults *are* the reference platform. ``firmware_sim/platform/reference.toml`` is generated
from :data:`SCHEMA` (``python tools/platform_doc.py``), and so is docs/platform.md's table; a
test keeps both current. A file may give any subset of keys; the rest take these defaults.
Friction keys and units are those of the params TOML (magnitudes, SI).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from protocol.image import FrictionParams
from protocol.tomlschema import (
    FRICTION_KEYS,
    ConfigError,
    Key,
    Schema,
    file_error,
    non_negative,
    parse_toml_bytes,
    positive,
    resolve,
)

TABLE1 = {
    "cw": FrictionParams(f_max=0.286, f_k=0.107, omega_s=0.002, m_v=0.025),
    "ccw": FrictionParams(f_max=0.359, f_k=0.184, omega_s=0.003, m_v=0.031),
}
"""The paper's Table 1 (magnitudes): the reference platform's friction truth."""


def _friction_keys(truth: FrictionParams) -> dict[str, Key]:
    return {name: replace(key, default=getattr(truth, name),
                          doc=key.doc + " (default: the paper's Table 1)")
            for name, key in FRICTION_KEYS.items()}


SCHEMA: Schema = {
    "axis": {
        "load_inertia_kg_m2": Key(0.009, positive, "> 0",
                                  "payload (gyro side) inertia: a compact EO turret's elevation "
                                  "axis with a small sensor package (calibrated: "
                                  "docs/calibration.md)"),
        "motor_inertia_kg_m2": Key(0.002, positive, "> 0",
                                   "rotor, shaft and bearing-side inertia, where friction acts "
                                   "(a frameless torque motor's rotor)"),
        "resonance_hz": Key(0.0, non_negative, ">= 0",
                            "first structural mode between shaft and payload (0: rigid). The "
                            "reference is rigid: a lightly damped mode under the eq 13 baseline's "
                            "unfiltered derivative rings (docs/calibration.md)"),
        "resonance_damping": Key(0.1, positive, "> 0",
                                 "modal damping ratio of that mode (bolted structure with "
                                 "damped mounts)"),
        "sub_steps": Key(8, lambda n: 1 <= n <= 1000, "1..1000",
                         "integration sub-steps per control period; the file is refused when "
                         "a stiffness or damping would make them unstable", int),
    },
    "motor": {
        "peak_torque_nm": Key(2.0, positive, "> 0", "torque limit of motor and amplifier"),
        "current_bandwidth_hz": Key(800.0, positive, "> 0",
                                    "current loop bandwidth (first-order lag); typical PWM "
                                    "amplifier at 20 kHz switching"),
        "torque_resolution_nm": Key(2.44e-4, non_negative, ">= 0",
                                    "torque quantisation step: 14 bits over ±peak (0: none)"),
    },
    "friction": {
        "drift": Key(1.0, positive, "> 0",
                     "scale on f_max, f_k and m_v (temperature, wear): robustness tests"),
        "ripple_fraction": Key(0.0, lambda x: 0.0 <= x < 0.5, "0 <= x < 0.5",
                               "position-dependent friction ripple amplitude, fraction of the "
                               "Stribeck curve"),
        "ripple_cycles_per_rev": Key(0, lambda n: n >= 0, ">= 0",
                                     "ripple periods per revolution (bearing balls, seals)", int),
    },
    "friction.cw": _friction_keys(TABLE1["cw"]),
    "friction.ccw": _friction_keys(TABLE1["ccw"]),
    "presliding": {
        "stiffness_nm_per_rad": Key(1.5e3, positive, "> 0",
                                    "bristle stiffness sigma_0: pre-sliding displacement at "
                                    "breakaway f_max/sigma_0 ≈ 190 µrad (bearings plus dynamic "
                                    "seals and cable wrap; calibrated: docs/calibration.md)"),
        "damping_nms_per_rad": Key(0.5, non_negative, ">= 0",
                                   "bristle damping sigma_1: whole while elastic, fading as "
                                   "sigma_1·exp(-(v/w_s)^2) once sliding (passive at any "
                                   "speed); 0.5 damps the pre-sliding mode at 6 % of critical "
                                   "(ball bearings ring lightly; calibrated)"),
        "elastic_fraction": Key(0.5, lambda x: 0.0 <= x < 1.0, "0 <= x < 1",
                                "elasto-plastic model: share of the breakaway deflection that is "
                                "purely elastic (no creep under held loads below it, as real "
                                "stiction); the rest creeps as the load nears breakaway "
                                "(greased seals; calibrated); 0 gives the LuGre model"),
    },
    "memory": {
        "slip_distance_cw_rad": Key(0.002, non_negative, ">= 0",
                                    "frictional memory (rate-and-state aging law): slip "
                                    "distance over which the Stribeck excess relaxes after a "
                                    "speed change, moving cw (0: no memory, the excess follows "
                                    "the speed at once). 2 mrad: 0.2 mm of slip at a 0.1 m "
                                    "seal radius (calibrated)"),
        "slip_distance_ccw_rad": Key(0.002, non_negative, ">= 0",
                                     "the same moving ccw; steady sliding is eq 7 exactly either "
                                     "way, and at rest the contact ages back to f_max. The "
                                     "contact's age is one: motion renews it over that way's "
                                     "slip distance (a distance far below the pre-sliding "
                                     "range forgets a rest at the first tremor), 0 leaves it "
                                     "to the other way"),
    },
    "gyro": {
        "bandwidth_hz": Key(59.5, positive, "> 0",
                            "rate gyro output bandwidth (first-order): a FOG behind its "
                            "decimation filter; the loop's dominant lag (calibrated)"),
        "noise_rms_rad_s": Key(3.5e-5, non_negative, ">= 0",
                               "white noise per sample, 0.002 °/s rms: a tactical FOG at 1 kHz"),
        "bias_rad_s": Key(0.0, lambda x: True, "any", "constant rate bias"),
        "lsb_rad_s": Key(1.75e-6, non_negative, ">= 0",
                         "output quantum 0.0001 °/s, far below the 0.0043 °/s the paper "
                         "resolves (0: none)"),
        "delay_samples": Key(0, lambda n: 0 <= n <= 100, "0..100",
                             "output delay in samples (internal filtering/transport)", int),
    },
    "encoder": {
        "counts_per_rev": Key(1 << 20, lambda n: n >= 4, ">= 4",
                              "relative-angle encoder resolution (20 bits: 6 µrad)", int),
    },
    "base": {
        "motion": Key("sine", lambda s: s in ("none", "sine", "file"), "none | sine | file",
                      "base motion: none (still), sine (the paper's Exp. 3), or a time series",
                      str),
        "amplitude_deg": Key(10.0, non_negative, ">= 0", "sine amplitude (Exp. 3: 10°)"),
        "frequency_hz": Key(1.0, positive, "> 0", "sine frequency (Exp. 3: about 1 Hz)"),
        "file": Key("", lambda s: True, "path",
                    "CSV of time_s,angle_rad for motion = file (relative to the TOML file), "
                    "linearly interpolated, held after its end", str),
    },
    "timing": {
        "bitrate": Key(1_000_000, lambda n: 10_000 <= n <= 1_000_000, "10 k..1 M",
                       "CAN bitrate, bit/s: sets frame transmission times", int),
        "compute_slot_s": Key(1e-4, non_negative, ">= 0",
                              "controller compute time between sensor frame and actuator "
                              "frame"),
    },
    "seed": {
        "value": Key(1, lambda n: n >= 0, ">= 0", "seed of every random source (gyro noise)",
                     int),
    },
}


@dataclass(frozen=True)
class AxisConfig:
    load_inertia_kg_m2: float
    motor_inertia_kg_m2: float
    resonance_hz: float
    resonance_damping: float
    sub_steps: int


@dataclass(frozen=True)
class MotorConfig:
    peak_torque_nm: float
    current_bandwidth_hz: float
    torque_resolution_nm: float


@dataclass(frozen=True)
class FrictionConfig:
    cw: FrictionParams
    ccw: FrictionParams
    drift: float
    ripple_fraction: float
    ripple_cycles_per_rev: int


@dataclass(frozen=True)
class PreslidingConfig:
    stiffness_nm_per_rad: float
    damping_nms_per_rad: float
    elastic_fraction: float


@dataclass(frozen=True)
class MemoryConfig:
    slip_distance_cw_rad: float
    slip_distance_ccw_rad: float

    @property
    def enabled(self) -> bool:
        return self.slip_distance_cw_rad > 0.0 or self.slip_distance_ccw_rad > 0.0


@dataclass(frozen=True)
class GyroConfig:
    bandwidth_hz: float
    noise_rms_rad_s: float
    bias_rad_s: float
    lsb_rad_s: float
    delay_samples: int


@dataclass(frozen=True)
class EncoderConfig:
    counts_per_rev: int


@dataclass(frozen=True)
class BaseConfig:
    motion: str
    amplitude_deg: float
    frequency_hz: float
    file: str
    samples: tuple[tuple[float, float], ...] = ()
    """(time_s, angle_rad) pairs loaded from ``file`` for motion = file."""


@dataclass(frozen=True)
class TimingConfig:
    bitrate: int
    compute_slot_s: float


@dataclass(frozen=True)
class PlatformConfig:
    """Everything the emulated axis is made of (see :data:`SCHEMA` for units and meaning)."""

    axis: AxisConfig
    motor: MotorConfig
    friction: FrictionConfig
    presliding: PreslidingConfig
    memory: MemoryConfig
    gyro: GyroConfig
    encoder: EncoderConfig
    base: BaseConfig
    timing: TimingConfig
    seed: int

    def with_base(self, motion: str, **changes: Any) -> PlatformConfig:
        """The same platform with other base motion (e.g. ``"none"`` for identification)."""
        return replace(self, base=replace(self.base, motion=motion, **changes))

    def with_friction(self, **changes: Any) -> PlatformConfig:
        """The same platform with friction options changed (e.g. ``drift=1.3``)."""
        return replace(self, friction=replace(self.friction, **changes))

    def with_seed(self, seed: int) -> PlatformConfig:
        return replace(self, seed=seed)


def stability_limit_problems(cfg: PlatformConfig, period_s: float) -> list[str]:
    """Reasons the sub-step would be too long for the stiffest dynamics (empty: stable).

    Symplectic Euler of a spring-mass is stable for omega·h < 2 and the explicit damping for
    c·h/J < 2; we require 0.5 and 1.0 for accuracy margin.
    """
    h = period_s / cfg.axis.sub_steps
    j_m = cfg.axis.motor_inertia_kg_m2
    problems = []
    w_bristle = math.sqrt(cfg.presliding.stiffness_nm_per_rad / j_m)
    if w_bristle * h > 0.5:
        problems.append(f"presliding.stiffness_nm_per_rad: bristle mode {w_bristle:.0f} rad/s "
                        f"needs axis.sub_steps >= {math.ceil(w_bristle * period_s / 0.5)}")
    if cfg.presliding.damping_nms_per_rad * h / j_m > 1.0:
        problems.append(f"presliding.damping_nms_per_rad: needs axis.sub_steps >= "
                        f"{math.ceil(cfg.presliding.damping_nms_per_rad * period_s / j_m)}")
    if cfg.axis.resonance_hz > 0:
        w_r = 2 * math.pi * cfg.axis.resonance_hz
        if w_r * h > 0.5:
            problems.append(f"axis.resonance_hz: mode {cfg.axis.resonance_hz} Hz needs "
                            f"axis.sub_steps >= {math.ceil(w_r * period_s / 0.5)}")
    return problems


def _load_base_samples(path: Path) -> tuple[tuple[float, float], ...]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ConfigError(f"base.file: cannot read {path} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"base.file: {path}: not UTF-8 text") from None
    samples = []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#") or line.lower().startswith("time"):
            continue
        try:
            t, angle = (float(x) for x in line.split(","))
        except ValueError:
            raise ConfigError(f"base.file: {path}:{lineno}: expected 'time_s,angle_rad'") from None
        if not (math.isfinite(t) and math.isfinite(angle)):
            raise ConfigError(f"base.file: {path}:{lineno}: {line!r} is not finite")
        if samples and t <= samples[-1][0]:
            raise ConfigError(f"base.file: {path}:{lineno}: time must increase")
        samples.append((t, angle))
    if len(samples) < 2:
        raise ConfigError(f"base.file: {path} needs at least two samples")
    return tuple(samples)


def platform_from_mapping(doc: Mapping[str, Any], base_dir: Path | None = None,
                          period_s: float = 1e-3) -> PlatformConfig:
    """Validate a parsed platform TOML (any subset of keys) and fill in the defaults."""
    r = resolve(doc, SCHEMA)
    for direction in ("cw", "ccw"):
        f = r[f"friction.{direction}"]
        if f["f_k"] > f["f_max"]:
            raise ConfigError(f"friction.{direction}.f_k: {f['f_k']} exceeds f_max {f['f_max']}")
    base = r["base"]
    samples: tuple[tuple[float, float], ...] = ()
    if base["motion"] == "file":
        if not base["file"]:
            raise ConfigError("base.file: required when base.motion = \"file\"")
        path = Path(base["file"])
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        samples = _load_base_samples(path)
    cfg = PlatformConfig(
        axis=AxisConfig(**r["axis"]),
        motor=MotorConfig(**r["motor"]),
        friction=FrictionConfig(cw=FrictionParams(**r["friction.cw"]),
                                ccw=FrictionParams(**r["friction.ccw"]), **r["friction"]),
        presliding=PreslidingConfig(**r["presliding"]),
        memory=MemoryConfig(**r["memory"]),
        gyro=GyroConfig(**r["gyro"]),
        encoder=EncoderConfig(**r["encoder"]),
        base=BaseConfig(**base, samples=samples),
        timing=TimingConfig(**r["timing"]),
        seed=r["seed"]["value"],
    )
    problems = stability_limit_problems(cfg, period_s)
    if problems:
        raise ConfigError("; ".join(problems))
    return cfg


def load_platform(path: str | Path | None = None) -> PlatformConfig:
    """Read a platform TOML (None: the reference platform)."""
    if path is None:
        return reference_platform()
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise file_error(path, exc) from None
    doc = parse_toml_bytes(data, str(path))
    try:
        return platform_from_mapping(doc, base_dir=Path(path).resolve().parent)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def reference_platform() -> PlatformConfig:
    """The reference platform: every default."""
    return platform_from_mapping({})


REFERENCE_PLATFORM_TOML = Path(__file__).with_name("reference.toml")
