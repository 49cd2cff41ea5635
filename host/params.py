"""Controller parameters TOML: schema, defaults (with rationale) and validation.

Friction (``[friction.cw]``, ``[friction.ccw]``) and ``[static_zone]`` ``f_yh``/``lambda_j`` are
required: they are what identification produces. Every other key has a documented default.
Values are magnitudes in SI units; a missing required key, a negative or out-of-range value and
an unknown key are each rejected with an error that names ``section.key``.

Each parameter is declared once, as a field of :class:`ControllerParams` (or
:class:`ObserverParams`) with its TOML key, default, check, rule and meaning
(:func:`setting`); :data:`SCHEMA`, the reader (:func:`params_from_mapping`) and the writer
(:func:`params_to_toml`) are derived from those fields.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from protocol.image import FEATURE_DOCS, FeatureFlag, FrictionParams
from protocol.tomlschema import (
    FRICTION_KEYS,
    REQUIRED,
    ConfigError,
    Key,
    Schema,
    anything,
    file_error,
    non_negative,
    parse_toml_bytes,
    positive,
    resolve,
)

ParamsError = ConfigError
"""The parameters file is unreadable, incomplete or inconsistent; the message names the key."""


def setting(section: str, spec: Key, key: str | None = None) -> Any:
    """A dataclass field declared with its TOML key ``[section] key`` (``key``: the field's
    name unless given) and the key's default, check, rule and meaning (``spec``): the one
    declaration of a parameter."""
    metadata = {"section": section, "key": key, "spec": spec}
    if spec.default is REQUIRED:
        return field(metadata=metadata)
    return field(default=spec.default, metadata=metadata)


def table(section: str, keys: dict[str, Key] | None = None) -> dict[str, Any]:
    """The metadata of a field that is a whole TOML table: ``keys`` (None: the fields of the
    field's own dataclass, each declared with :func:`setting`)."""
    return {"section": section, "keys": keys}


FEATURE_KEYS: dict[str, Key] = {
    flag.name.lower(): Key(flag in FeatureFlag.fcpid(), anything, "true/false",
                           FEATURE_DOCS[flag], bool)
    for flag in FeatureFlag
}
"""``[features]``: one switch per feature flag, on by default in the paper's FCPID."""


@dataclass(frozen=True)
class ObserverParams:
    """The friction observer's design (SI units; ``[observer]``)."""

    inertia_kg_m2: float = setting("observer", spec=Key(
        0.011, positive, "> 0",
        "kg·m², the axis's inertia as the observer's model has it "
        "(fcpid identify measures it); default: the reference axis"))
    gyro_bandwidth_hz: float = setting("observer", spec=Key(
        59.5, positive, "> 0",
        "Hz, the rate gyro's bandwidth (first-order lag; fcpid "
        "identify measures it); default: the reference gyro"))
    gyro_delay_samples: int = setting("observer", spec=Key(
        0, lambda x: 0 <= x <= 2, "0..2",
        "the gyro's output delay in control periods (fcpid identify "
        "measures it)", int))
    actuation_delay_s: float = setting("observer", spec=Key(
        0.00037, non_negative, ">= 0 and below the period",
        "s, from the gyro sample to the new torque taking effect: "
        "sensor frame, compute slot, actuator frame (two 8-byte "
        "frames at 1 Mbit/s and 0.1 ms)"))
    motor_bandwidth_hz: float = setting("observer", spec=Key(
        800.0, non_negative, ">= 0",
        "Hz, the current loop's bandwidth (first-order lag; 0: "
        "torque follows at once)"))
    process_noise: float = setting("observer", spec=Key(
        1e4, positive, "> 0",
        "N²·m²/s³, spectral density of the friction's rate of change "
        "the Kalman gain assumes: the observer's speed against its "
        "noise"))
    rest_noise_ratio: float = setting("observer", spec=Key(
        1e-3, positive, "> 0",
        "process_noise while the axis is held at rest (the commanded "
        "speed and the base rate zero), as a fraction: held still the "
        "friction changes only as a load does, and the gyro's noise "
        "would otherwise reach the command through the full gain"))
    gyro_noise_rad_s: float = setting("observer", spec=Key(
        3.5e-5, positive, "> 0",
        "rad/s rms per sample, the gyro's noise (the Kalman gain's "
        "measurement noise)"))
    bound_margin: float = setting("observer", spec=Key(
        0.25, non_negative, ">= 0",
        "the estimate is clamped to (1 + margin) times the largest eq 7 "
        "friction up to the speed limit"))
    derivative_scale: float = setting("observer", spec=Key(
        1.0, lambda x: 0.0 <= x <= 1.0, "0..1",
        "share of pid.kd an image with the observer runs: the "
        "estimate raises the loop's gain beyond the gyro's bandwidth, "
        "where the derivative's gain costs more phase than its lead "
        "gives (fcpid identify chooses it with process_noise)"))
    model: str = setting("observer", spec=Key(
        "forward", lambda x: x in ("forward", "zoh"), "forward | zoh",
        "the observer's discrete model: forward (Euler steps of the rigid axis "
        "and the gyro lag, the command acting at once) or zoh (the exact "
        "discretisation with actuation delay and motor lag)", str))


@dataclass(frozen=True)
class ControllerParams:
    """Everything a controller image is built from, in SI units; each field declares its
    TOML key (:func:`setting`)."""

    cw: FrictionParams = field(metadata=table("friction.cw", FRICTION_KEYS))
    ccw: FrictionParams = field(metadata=table("friction.ccw", FRICTION_KEYS))
    f_yh: float = setting("static_zone", spec=Key(
        REQUIRED, lambda x: 0.5 < x < 1.0, "0.5 < f_yh < 1",
        "sigmoid value reached at t_yh (eq 4)"))
    lambda_j: float = setting("static_zone", spec=Key(
        REQUIRED, positive, "> 0",
        "s·sqrt(N·m), eq 12: t_yh = lambda_j / sqrt(u_in)"))
    presliding_stiffness_cw: float = setting(
        "presliding", key="stiffness_cw_nm_per_rad", spec=Key(
            1500.0, positive, "> 0",
            "N·m/rad, PRESLIDING's initial stiffness moving cw: "
            "the identified pre-sliding stiffness (fcpid identify); "
            "default: the reference emulator's bristles"))
    presliding_stiffness_ccw: float = setting(
        "presliding", key="stiffness_ccw_nm_per_rad", spec=Key(
            1500.0, positive, "> 0",
            "N·m/rad, the same moving ccw"))
    dahl_exponent: float = setting("presliding", spec=Key(
        1.0, lambda x: 0.1 <= x <= 4.0, "0.1 <= i <= 4",
        "Dahl's exponent i: dF/dx = stiffness·(1 - F/F_c)^i; 1 is "
        "Dahl's classical law"))
    t_yh_min_s: float = setting("static_zone", spec=Key(
        0.002, positive, "> 0",
        "s; eq 12 is clamped: a large start-up output must not make the "
        "static zone vanish"))
    t_yh_max_s: float = setting("static_zone", spec=Key(
        0.1, positive, "> 0",
        "s; a tiny start-up output must not hold the static zone for ever"))
    kp: float = setting("pid", spec=Key(
        5.0, non_negative, ">= 0", "N·m/(rad/s), proportional gain (eq 13)"))
    ki: float = setting("pid", spec=Key(
        100.0, non_negative, ">= 0", "N·m/rad, integral gain (eq 13)"))
    kd: float = setting("pid", spec=Key(
        0.002, non_negative, ">= 0", "N·m·s²/rad, derivative gain (eq 13)"))
    t_f: float = setting("pid", spec=Key(
        0.002, non_negative, ">= 0",
        "s, incomplete-derivative filter time constant T_f (eq 16)"))
    lambda1: float = setting("pid", spec=Key(
        0.005, non_negative, ">= 0",
        "rad/s, full integration below this |error| (eq 14)"))
    lambda2: float = setting("pid", spec=Key(
        0.05, positive, "> lambda1",
        "rad/s, no integration above this |error| (eq 14)"))
    tau_g: float = setting("accel_feedback", spec=Key(
        2e-4, non_negative, ">= 0",
        "N·m·s²/rad, acceleration feedback gain tau_g (eq 17)"))
    a_g: float = setting("accel_feedback", spec=Key(
        0.001, non_negative, ">= 0",
        "N·m, dead band a_g (eq 17): with tau_g 2e-4, 5 rad/s², 100x what gyro "
        "noise produces, so noise is not fed back"))
    omega_g: float = setting("accel_feedback", spec=Key(
        0.02, non_negative, ">= 0",
        "rad/s, feedback only at |w| <= omega_g, so response speed is kept (eq 17)"))
    loop_bandwidth_hz: float = setting("feedforward", spec=Key(
        30.0, positive, "> 0",
        "Hz, bandwidth of G_q, the closed speed loop model "
        "(first-order lag) that turns the reference into the "
        "estimated speed (Fig. 1b)"))
    kpos: float = setting("position", spec=Key(
        20.0, non_negative, ">= 0",
        "1/s, outer position loop gain (speed reference per rad of error)"))
    torque_limit_nm: float = setting("limits", key="torque_nm", spec=Key(
        1.5, positive, "> 0", "N·m, output saturation (|command| limit)"))
    speed_limit_rad_s: float = setting("limits", key="speed_rad_s", spec=Key(
        2.0, positive, "> 0", "rad/s, |speed reference| limit"))
    speed_fs_rad_s: float = setting("scaling", spec=Key(
        4.0, positive, "> 0",
        "rad/s, Q31 full scale: above the 1.1 rad/s peak rate of 10° "
        "at 1 Hz base motion with margin; LSB 1.9e-9 rad/s"))
    torque_fs_nm: float = setting("scaling", spec=Key(
        2.0, positive, "> 0",
        "N·m, peak drive torque = Q15 full scale; LSB 61 µN·m"))
    period_s: float = setting("timing", spec=Key(
        0.001, positive, "> 0", "s, control period T (1 kHz, as in the paper)"))
    hardware_id: int = setting("identity", spec=Key(
        1, lambda x: 0 <= x <= 0xFFFF, "0..65535",
        "drive hardware id the image is for", int))
    axis_id: int = setting("identity", spec=Key(
        1, lambda x: 0 <= x <= 0xFF, "0..255", "axis the image is for", int))
    observer: ObserverParams = field(default=ObserverParams(), metadata=table("observer"))
    features: FeatureFlag = field(default=FeatureFlag.fcpid(),
                                  metadata=table("features", FEATURE_KEYS))

    @property
    def derivative_gain(self) -> float:
        """N·m·s²/rad, the derivative gain the image runs: ``kd``, times
        ``observer.derivative_scale`` when the features include OBSERVER."""
        if self.features & FeatureFlag.OBSERVER:
            return self.kd * self.observer.derivative_scale
        return self.kd

    def with_features(self, features: FeatureFlag) -> ControllerParams:
        """The same parameters with another feature set (e.g. the PID baseline)."""
        return replace(self, features=features)


def params_from_mapping(doc: Mapping[str, Any]) -> ControllerParams:
    """Validate a parsed TOML document and fill in defaults."""
    resolved = resolve(doc, SCHEMA)
    for direction in ("cw", "ccw"):
        f = resolved[f"friction.{direction}"]
        if f["f_k"] > f["f_max"]:
            raise ParamsError(f"friction.{direction}.f_k: {f['f_k']} exceeds f_max {f['f_max']}")
    pid, sz, lim, sc = resolved["pid"], resolved["static_zone"], resolved["limits"], \
        resolved["scaling"]
    if pid["lambda2"] <= pid["lambda1"]:
        raise ParamsError(f"pid.lambda2: {pid['lambda2']} must exceed pid.lambda1 "
                          f"{pid['lambda1']}")
    if sz["t_yh_max_s"] < sz["t_yh_min_s"]:
        raise ParamsError("static_zone.t_yh_max_s: must not be below t_yh_min_s")
    if lim["torque_nm"] > sc["torque_fs_nm"]:
        raise ParamsError(f"limits.torque_nm: {lim['torque_nm']} exceeds "
                          f"scaling.torque_fs_nm {sc['torque_fs_nm']}")
    if lim["speed_rad_s"] > sc["speed_fs_rad_s"]:
        raise ParamsError(f"limits.speed_rad_s: {lim['speed_rad_s']} exceeds "
                          f"scaling.speed_fs_rad_s {sc['speed_fs_rad_s']}")
    for direction in ("cw", "ccw"):
        f = resolved[f"friction.{direction}"]
        if f["f_max"] > lim["torque_nm"]:
            raise ParamsError(f"friction.{direction}.f_max: {f['f_max']} exceeds "
                              f"limits.torque_nm {lim['torque_nm']}")
    if resolved["observer"]["actuation_delay_s"] >= resolved["timing"]["period_s"]:
        raise ParamsError("observer.actuation_delay_s: must be shorter than timing.period_s")
    values: dict[str, Any] = {}
    for f in fields(ControllerParams):
        table = resolved[f.metadata["section"]]
        if f.name in ("cw", "ccw"):
            values[f.name] = FrictionParams(**table)
        elif f.name == "observer":
            values[f.name] = ObserverParams(**table)
        elif f.name == "features":
            values[f.name] = FeatureFlag(sum(int(flag) for flag in FeatureFlag
                                             if table[flag.name.lower()]))
        else:
            values[f.name] = table[f.metadata["key"] or f.name]
    return ControllerParams(**values)


def load_params(path: str | Path) -> ControllerParams:
    """Read and validate a params TOML file."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise file_error(path, exc) from None
    doc = parse_toml_bytes(data, str(path))
    try:
        return params_from_mapping(doc)
    except ParamsError as exc:
        raise ParamsError(f"{path}: {exc}") from None


REFERENCE_PARAMS = Path(__file__).with_name("data") / "params_table1.toml"
"""The paper's Table 1 friction with the default controller settings."""


def _schema() -> Schema:
    """Every TOML table and key, in the order the fields declare them."""
    schema: Schema = {}
    for f in fields(ControllerParams):
        section = f.metadata["section"]
        if "keys" in f.metadata:
            keys = f.metadata["keys"]
            schema[section] = dict(keys) if keys is not None else {
                g.metadata["key"] or g.name: g.metadata["spec"] for g in fields(ObserverParams)}
        else:
            schema.setdefault(section, {})[f.metadata["key"] or f.name] = f.metadata["spec"]
    return schema


SCHEMA: Schema = _schema()
"""The params TOML's tables and keys (``section`` -> ``key`` -> :class:`Key`), derived from
the fields of :class:`ControllerParams`."""


def _toml_values(params: ControllerParams) -> dict[str, dict[str, Any]]:
    """``params`` as :data:`SCHEMA`'s tables: ``section`` -> ``key`` -> value."""
    out: dict[str, dict[str, Any]] = {}
    for f in fields(ControllerParams):
        section, value = f.metadata["section"], getattr(params, f.name)
        if f.name in ("cw", "ccw", "observer"):
            out[section] = {key: getattr(value, key) for key in SCHEMA[section]}
        elif f.name == "features":
            out[section] = {flag.name.lower(): bool(value & flag) for flag in FeatureFlag}
        else:
            out.setdefault(section, {})[f.metadata["key"] or f.name] = value
    return out


def checked_params(params: ControllerParams) -> ControllerParams:
    """``params`` checked as a params file is (every key's rule, and the rules between keys):
    ParamsError naming ``section.key`` for what a file could not hold, else the params as a
    file would give them (equal to ``params``; numbers as the schema's kinds)."""
    doc: dict[str, Any] = {}
    for section, keys in _toml_values(params).items():
        table = doc
        for part in section.split("."):
            table = table.setdefault(part, {})
        table.update(keys)
    return params_from_mapping(doc)


def params_to_toml(params: ControllerParams, comment: str) -> str:
    """``params`` as a params TOML that :func:`load_params` reads back to the same values
    (``comment`` heads it, a line of its own)."""
    blocks = [[f"[{section}]", *(f"{key} = {_toml_value(value)}" for key, value in keys.items())]
              for section, keys in _toml_values(params).items()]
    return "\n".join([f"# {comment}", "", *("\n".join(b) + "\n" for b in blocks)]).rstrip() \
        + "\n"


def _toml_value(value: Any) -> str:
    """A TOML literal: true/false, or the value's shortest round-trip repr."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)
