"""Controller parameters TOML: schema, defaults (with rationale) and validation.

Friction (``[friction.cw]``, ``[friction.ccw]``) and ``[static_zone]`` ``f_yh``/``lambda_j`` are
required: they are what identification produces. Every other key has a documented default.
Values are magnitudes in SI units; a missing required key, a negative or out-of-range value and
an unknown key are each rejected with an error that names ``section.key``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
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

SCHEMA: Schema = {
    "friction.cw": FRICTION_KEYS,
    "friction.ccw": FRICTION_KEYS,
    "static_zone": {
        "f_yh": Key(REQUIRED, lambda x: 0.5 < x < 1.0, "0.5 < f_yh < 1",
                    "sigmoid value reached at t_yh (eq 4)"),
        "lambda_j": Key(REQUIRED, positive, "> 0",
                        "s·sqrt(N·m), eq 12: t_yh = lambda_j / sqrt(u_in)"),
        "t_yh_min_s": Key(0.002, positive, "> 0",
                          "s; eq 12 is clamped: a large start-up output must not make the "
                          "static zone vanish"),
        "t_yh_max_s": Key(0.1, positive, "> 0",
                          "s; a tiny start-up output must not hold the static zone for ever"),
    },
    "presliding": {
        "stiffness_cw_nm_per_rad": Key(1500.0, positive, "> 0",
                                       "N·m/rad, PRESLIDING's initial stiffness moving cw: "
                                       "the identified pre-sliding stiffness (fcpid identify); "
                                       "default: the reference emulator's bristles"),
        "stiffness_ccw_nm_per_rad": Key(1500.0, positive, "> 0",
                                        "N·m/rad, the same moving ccw"),
        "dahl_exponent": Key(1.0, lambda x: 0.1 <= x <= 4.0, "0.1 <= i <= 4",
                             "Dahl's exponent i: dF/dx = stiffness·(1 - F/F_c)^i; 1 is "
                             "Dahl's classical law"),
    },
    "pid": {
        "kp": Key(5.0, non_negative, ">= 0", "N·m/(rad/s), proportional gain (eq 13)"),
        "ki": Key(100.0, non_negative, ">= 0", "N·m/rad, integral gain (eq 13)"),
        "kd": Key(0.002, non_negative, ">= 0", "N·m·s²/rad, derivative gain (eq 13)"),
        "t_f": Key(0.002, non_negative, ">= 0",
                   "s, incomplete-derivative filter time constant T_f (eq 16)"),
        "lambda1": Key(0.005, non_negative, ">= 0",
                       "rad/s, full integration below this |error| (eq 14)"),
        "lambda2": Key(0.05, positive, "> lambda1",
                       "rad/s, no integration above this |error| (eq 14)"),
    },
    "accel_feedback": {
        "tau_g": Key(2e-4, non_negative, ">= 0",
                     "N·m·s²/rad, acceleration feedback gain tau_g (eq 17)"),
        "a_g": Key(0.001, non_negative, ">= 0",
                   "N·m, dead band a_g (eq 17): with tau_g 2e-4, 5 rad/s², 100x what gyro "
                   "noise produces, so noise is not fed back"),
        "omega_g": Key(0.02, non_negative, ">= 0",
                       "rad/s, feedback only at |w| <= omega_g, so response speed is kept (eq 17)"),
    },
    "feedforward": {
        "loop_bandwidth_hz": Key(30.0, positive, "> 0",
                                 "Hz, bandwidth of G_q, the closed speed loop model "
                                 "(first-order lag) that turns the reference into the "
                                 "estimated speed (Fig. 1b)"),
    },
    "position": {
        "kpos": Key(20.0, non_negative, ">= 0",
                    "1/s, outer position loop gain (speed reference per rad of error)"),
    },
    "limits": {
        "torque_nm": Key(1.5, positive, "> 0", "N·m, output saturation (|command| limit)"),
        "speed_rad_s": Key(2.0, positive, "> 0", "rad/s, |speed reference| limit"),
    },
    "scaling": {
        "speed_fs_rad_s": Key(4.0, positive, "> 0",
                              "rad/s, Q31 full scale: above the 1.1 rad/s peak rate of 10° "
                              "at 1 Hz base motion with margin; LSB 1.9e-9 rad/s"),
        "torque_fs_nm": Key(2.0, positive, "> 0",
                            "N·m, peak drive torque = Q15 full scale; LSB 61 µN·m"),
    },
    "timing": {
        "period_s": Key(0.001, positive, "> 0", "s, control period T (1 kHz, as in the paper)"),
    },
    "identity": {
        "hardware_id": Key(1, lambda x: 0 <= x <= 0xFFFF, "0..65535",
                           "drive hardware id the image is for", int),
        "axis_id": Key(1, lambda x: 0 <= x <= 0xFF, "0..255", "axis the image is for", int),
    },
    "observer": {
        "inertia_kg_m2": Key(0.011, positive, "> 0",
                             "kg·m², the axis's inertia as the observer's model has it "
                             "(fcpid identify measures it); default: the reference axis"),
        "gyro_bandwidth_hz": Key(59.5, positive, "> 0",
                                 "Hz, the rate gyro's bandwidth (first-order lag; fcpid "
                                 "identify measures it); default: the reference gyro"),
        "gyro_delay_samples": Key(0, lambda x: 0 <= x <= 2, "0..2",
                                  "the gyro's output delay in control periods (fcpid identify "
                                  "measures it)", int),
        "actuation_delay_s": Key(0.00037, non_negative, ">= 0 and below the period",
                                 "s, from the gyro sample to the new torque taking effect: "
                                 "sensor frame, compute slot, actuator frame (two 8-byte "
                                 "frames at 1 Mbit/s and 0.1 ms)"),
        "motor_bandwidth_hz": Key(800.0, non_negative, ">= 0",
                                  "Hz, the current loop's bandwidth (first-order lag; 0: "
                                  "torque follows at once)"),
        "process_noise": Key(1e4, positive, "> 0",
                             "N²·m²/s³, spectral density of the friction's rate of change "
                             "the Kalman gain assumes: the observer's speed against its "
                             "noise"),
        "rest_noise_ratio": Key(1e-3, positive, "> 0",
                                "process_noise while the axis is held at rest (the commanded "
                                "speed and the base rate zero), as a fraction: held still the "
                                "friction changes only as a load does, and the gyro's noise "
                                "would otherwise reach the command through the full gain"),
        "gyro_noise_rad_s": Key(3.5e-5, positive, "> 0",
                                "rad/s rms per sample, the gyro's noise (the Kalman gain's "
                                "measurement noise)"),
        "bound_margin": Key(0.25, non_negative, ">= 0",
                            "the estimate is clamped to (1 + margin) times the largest eq 7 "
                            "friction up to the speed limit"),
        "derivative_scale": Key(1.0, lambda x: 0.0 <= x <= 1.0, "0..1",
                                "share of pid.kd an image with the observer runs: the "
                                "estimate raises the loop's gain beyond the gyro's bandwidth, "
                                "where the derivative's gain costs more phase than its lead "
                                "gives (fcpid identify chooses it with process_noise)"),
        "model": Key("forward", lambda x: x in ("forward", "zoh"), "forward | zoh",
                     "the observer's discrete model: forward (Euler steps of the rigid axis "
                     "and the gyro lag, the command acting at once) or zoh (the exact "
                     "discretisation with actuation delay and motor lag)", str),
    },
    "features": {
        flag.name.lower(): Key(flag in FeatureFlag.fcpid(), anything, "true/false",
                               FEATURE_DOCS[flag], bool)
        for flag in FeatureFlag
    },
}


ParamsError = ConfigError
"""The parameters file is unreadable, incomplete or inconsistent; the message names the key."""


@dataclass(frozen=True)
class ObserverParams:
    """The friction observer's design (SI units; see :data:`SCHEMA` ``[observer]``)."""

    inertia_kg_m2: float = 0.011
    gyro_bandwidth_hz: float = 59.5
    gyro_delay_samples: int = 0
    actuation_delay_s: float = 0.00037
    motor_bandwidth_hz: float = 800.0
    process_noise: float = 1e4
    rest_noise_ratio: float = 1e-3
    gyro_noise_rad_s: float = 3.5e-5
    bound_margin: float = 0.25
    derivative_scale: float = 1.0
    model: str = "forward"


@dataclass(frozen=True)
class ControllerParams:
    """Everything a controller image is built from, in SI units (see :data:`SCHEMA`)."""

    cw: FrictionParams
    ccw: FrictionParams
    f_yh: float
    lambda_j: float
    presliding_stiffness_cw: float
    presliding_stiffness_ccw: float
    dahl_exponent: float
    t_yh_min_s: float
    t_yh_max_s: float
    kp: float
    ki: float
    kd: float
    t_f: float
    lambda1: float
    lambda2: float
    tau_g: float
    a_g: float
    omega_g: float
    loop_bandwidth_hz: float
    kpos: float
    torque_limit_nm: float
    speed_limit_rad_s: float
    speed_fs_rad_s: float
    torque_fs_nm: float
    period_s: float
    hardware_id: int
    axis_id: int
    features: FeatureFlag
    observer: ObserverParams = ObserverParams()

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
    features = FeatureFlag(0)
    for flag in FeatureFlag:
        if resolved["features"][flag.name.lower()]:
            features |= flag
    if resolved["observer"]["actuation_delay_s"] >= resolved["timing"]["period_s"]:
        raise ParamsError("observer.actuation_delay_s: must be shorter than timing.period_s")
    acc, ff = resolved["accel_feedback"], resolved["feedforward"]
    return ControllerParams(
        cw=FrictionParams(**resolved["friction.cw"]),
        ccw=FrictionParams(**resolved["friction.ccw"]),
        f_yh=sz["f_yh"], lambda_j=sz["lambda_j"],
        presliding_stiffness_cw=resolved["presliding"]["stiffness_cw_nm_per_rad"],
        presliding_stiffness_ccw=resolved["presliding"]["stiffness_ccw_nm_per_rad"],
        dahl_exponent=resolved["presliding"]["dahl_exponent"],
        t_yh_min_s=sz["t_yh_min_s"], t_yh_max_s=sz["t_yh_max_s"],
        kp=pid["kp"], ki=pid["ki"], kd=pid["kd"], t_f=pid["t_f"],
        lambda1=pid["lambda1"], lambda2=pid["lambda2"],
        tau_g=acc["tau_g"], a_g=acc["a_g"], omega_g=acc["omega_g"],
        loop_bandwidth_hz=ff["loop_bandwidth_hz"],
        kpos=resolved["position"]["kpos"],
        torque_limit_nm=lim["torque_nm"], speed_limit_rad_s=lim["speed_rad_s"],
        speed_fs_rad_s=sc["speed_fs_rad_s"], torque_fs_nm=sc["torque_fs_nm"],
        period_s=resolved["timing"]["period_s"],
        hardware_id=resolved["identity"]["hardware_id"],
        axis_id=resolved["identity"]["axis_id"],
        features=features,
        observer=ObserverParams(**resolved["observer"]),
    )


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


def params_to_toml(params: ControllerParams, comment: str) -> str:
    """``params`` as a params TOML that :func:`load_params` reads back to the same values
    (``comment`` heads it, a line of its own)."""
    def direction(name: str, f: FrictionParams) -> list[str]:
        return [f"[friction.{name}]", f"f_max = {f.f_max!r}", f"f_k = {f.f_k!r}",
                f"omega_s = {f.omega_s!r}", f"m_v = {f.m_v!r}", ""]

    p = params
    lines = [f"# {comment}", "", *direction("cw", p.cw), *direction("ccw", p.ccw),
             "[static_zone]", f"f_yh = {p.f_yh!r}", f"lambda_j = {p.lambda_j!r}",
             f"t_yh_min_s = {p.t_yh_min_s!r}", f"t_yh_max_s = {p.t_yh_max_s!r}", "",
             "[presliding]", f"stiffness_cw_nm_per_rad = {p.presliding_stiffness_cw!r}",
             f"stiffness_ccw_nm_per_rad = {p.presliding_stiffness_ccw!r}",
             f"dahl_exponent = {p.dahl_exponent!r}", "",
             "[pid]", f"kp = {p.kp!r}", f"ki = {p.ki!r}", f"kd = {p.kd!r}",
             f"t_f = {p.t_f!r}", f"lambda1 = {p.lambda1!r}", f"lambda2 = {p.lambda2!r}", "",
             "[accel_feedback]", f"tau_g = {p.tau_g!r}", f"a_g = {p.a_g!r}",
             f"omega_g = {p.omega_g!r}", "",
             "[feedforward]", f"loop_bandwidth_hz = {p.loop_bandwidth_hz!r}", "",
             "[position]", f"kpos = {p.kpos!r}", "",
             "[limits]", f"torque_nm = {p.torque_limit_nm!r}",
             f"speed_rad_s = {p.speed_limit_rad_s!r}", "",
             "[scaling]", f"speed_fs_rad_s = {p.speed_fs_rad_s!r}",
             f"torque_fs_nm = {p.torque_fs_nm!r}", "",
             "[timing]", f"period_s = {p.period_s!r}", "",
             "[identity]", f"hardware_id = {p.hardware_id!r}", f"axis_id = {p.axis_id!r}", "",
             "[observer]", *(f"{name} = {getattr(p.observer, name)!r}"
                             for name in ObserverParams.__dataclass_fields__), "",
             "[features]"]
    lines += [f"{flag.name.lower()} = {'true' if p.features & flag else 'false'}"
              for flag in FeatureFlag]
    return "\n".join(lines) + "\n"
