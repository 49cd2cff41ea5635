"""The image's layout: its constants, section kinds and the construct structs of the header
and sections; the parameter block's fields, each with its wire format and rule
(:func:`wire`), from which the PARAMS struct is derived."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields
from typing import Any

from construct import (
    Array,
    Bytes,
    Float64l,
    Int8ul,
    Int16sl,
    Int16ul,
    Int32sl,
    Int32ul,
    Padding,
    Struct,
)

from protocol.image.conversions import (
    Conversion,
    derivative_beta_q31,
    fraction_of_full_scale_q31,
    gain_q23,
    one_pole_q31,
    per_tick_q31,
    speed_gain,
    speed_q31,
    ticks_q16,
    torque_q31,
)
from protocol.scaling import Q15_FRAC_BITS, Scalings

IMAGE_MAGIC = b"FCPI"
FORMAT_VERSION = 5
"""5: the share of the PID's derivative gain the observer's loop runs (OBSERVER section,
``kd_share_q15``). 4: the
friction observer (flag OBSERVER, the OBSERVER section with its discrete model and gain, the
observer's design values in DESIGN). 3: the pre-sliding feed-forward (flag
PRESLIDING, per-direction ``presliding_k_q23``, the LUT_PRESLIDING section) and the base-rate
path BASE_DIRECT; the image CRC leaves out the header CRC field (version 2's covered it, and a
CRC over a block and its own CRC is a constant, so it could not see header fields). 2: the
header's former reserved u16 at offset 30 holds ``security_counter``, and a signature trailer
may follow the image CRC. A drive runs one version and refuses every other
(ImageVersionError): rebuild older images from their params."""
HEADER_SIZE = 36
CRC_SIZE = 4
MAX_LUT_POINTS = 1025
MAX_SECURITY_COUNTER = 0xFFFF


class SectionKind(enum.IntEnum):
    """Kinds of image sections; each must appear exactly once."""

    PARAMS = 1
    LUT_STRIBECK_CW = 2
    LUT_STRIBECK_CCW = 3
    LUT_SIGMOID = 4
    DESIGN = 5
    LUT_PRESLIDING = 6
    """The Dahl shape h(v) = v**i over v in [0, 1], Q15 (see PRESLIDING)."""
    OBSERVER = 7
    """The friction observer's discrete model and gain (see OBSERVER)."""


HeaderStruct = Struct(
    "magic" / Bytes(4),
    "format_version" / Int16ul,
    "header_size" / Int16ul,
    "hardware_id" / Int16ul,
    "axis_id" / Int8ul,
    Padding(1),
    "image_length" / Int32ul,
    "period_ns" / Int32ul,
    "speed_fs_urad_s" / Int32ul,
    "torque_fs_unm" / Int32ul,
    "section_count" / Int16ul,
    "security_counter" / Int16ul,
    "header_crc32" / Int32ul,
)
assert HeaderStruct.sizeof() == HEADER_SIZE

SectionHeaderStruct = Struct("kind" / Int16ul, "length" / Int32ul)
SECTION_HEADER_SIZE = SectionHeaderStruct.sizeof()

KD_SHARE_ONE_Q15 = 1 << Q15_FRAC_BITS
"""The observer's whole share of the PID's derivative gain (Q15 1.0)."""
OBSERVER_MAX_STATES = 6
"""States the observer section has room for (the C drive's arrays are this size)."""
ObserverStruct = Struct(
    "states" / Int8ul,
    "measured" / Int8ul,
    "disturbance" / Int8ul,
    "start_mask" / Int8ul,
    "bound_q31" / Int32sl,
    "kd_share_q15" / Int32sl,
    "phi_q23" / Array(OBSERVER_MAX_STATES * OBSERVER_MAX_STATES, Int32sl),
    "gamma_prev_q23" / Array(OBSERVER_MAX_STATES, Int32sl),
    "gamma_new_q23" / Array(OBSERVER_MAX_STATES, Int32sl),
    "gain_q23" / Array(OBSERVER_MAX_STATES, Int32sl),
    "rest_gain_q23" / Array(OBSERVER_MAX_STATES, Int32sl),
)

FrictionDesignStruct = Struct(
    "f_max" / Float64l, "f_k" / Float64l, "omega_s" / Float64l, "m_v" / Float64l
)
DesignStruct = Struct(
    "cw" / FrictionDesignStruct,
    "ccw" / FrictionDesignStruct,
    "f_yh" / Float64l,
    "lambda_j" / Float64l,
    "presliding_stiffness_cw" / Float64l,
    "presliding_stiffness_ccw" / Float64l,
    "dahl_exponent" / Float64l,
    "observer" / Struct(
        "inertia_kg_m2" / Float64l,
        "gyro_bandwidth_hz" / Float64l,
        "gyro_delay_samples" / Float64l,
        "actuation_delay_s" / Float64l,
        "motor_bandwidth_hz" / Float64l,
        "process_noise" / Float64l,
        "gyro_noise_rad_s" / Float64l,
        "bound_nm" / Float64l,
    ),
)


@dataclass(frozen=True)
class ImageHeader:
    """Identity and physical scalings of an image (integers, so host and drive agree exactly).

    ``period_ns``: control period T in ns. ``speed_fs_urad_s``: full-scale speed in µrad/s.
    ``torque_fs_unm``: full-scale (peak) torque in µN·m. ``security_counter``: the image's
    security release (0..65535); a drive refuses a download below the one it runs.
    """

    hardware_id: int
    axis_id: int
    period_ns: int
    speed_fs_urad_s: int
    torque_fs_unm: int
    format_version: int = FORMAT_VERSION
    security_counter: int = 0

    @property
    def scalings(self) -> Scalings:
        """The float view of the header scalings used by host-side conversions."""
        return Scalings(
            speed_fs_rad_s=self.speed_fs_urad_s * 1e-6,
            torque_fs_nm=self.torque_fs_unm * 1e-6,
            period_s=self.period_ns * 1e-9,
        )


NON_NEGATIVE = "non-negative"
"""A coefficient's rule (:func:`wire`): it must not be negative (the image is refused)."""


def wire(subcon: Any, rule: str | None = None, padding_after: int = 0,
         did: int | None = None, si: Conversion | None = None) -> dict[str, Any]:
    """The metadata of a coefficient field, its one declaration: its wire format (a
    construct, little-endian), its rule, the padding bytes after it, its DID on the bus
    (``did``: written out, never derived from field order; for a per-direction field, its
    offset from its direction's base DID) and, for a scalar coefficient made from one
    controller parameter, its SI meaning (``si``). The section's struct is derived from
    these (:func:`struct_of`), and so are :data:`protocol.uds.PARAMETER_DIDS`
    (:func:`parameter_dids`) and the host's conversions (:func:`scalar_conversions`); the
    rule is checked (by ``validate_coefficients`` and the C parser) for
    :class:`ControllerCoefficients`' own fields, :func:`non_negative_coefficients`: the
    per-direction fields' rules are written out in both."""
    return {"wire": subcon, "rule": rule, "padding_after": padding_after, "did": did,
            "si": si}


def struct_of(cls: type) -> Struct:
    """The construct struct of a dataclass whose fields carry :func:`wire` metadata, in field
    order: the layout is declared once, beside the field it encodes."""
    parts: list[Any] = []
    for f in fields(cls):
        parts.append(f.name / f.metadata["wire"])
        if f.metadata["padding_after"]:
            parts.append(Padding(f.metadata["padding_after"]))
    return Struct(*parts)


def non_negative_coefficients() -> tuple[str, ...]:
    """The coefficients whose rule is :data:`NON_NEGATIVE`, in field order."""
    return tuple(f.name for f in fields(ControllerCoefficients)
                 if f.metadata.get("rule") == NON_NEGATIVE)


@dataclass(frozen=True)
class DirectionCoefficients:
    """Per-direction friction coefficients of the fixed-point tick.

    ``f_max_q15``, ``f_k_q15``: breakaway and Coulomb torque, Q15 of full-scale torque.
    ``m_v_q23``: viscous slope, Q8.23 torque-fraction per speed-fraction.
    ``lut_inv_step``, ``lut_inv_shift``: ``(|w_q31| * lut_inv_step) >> lut_inv_shift`` is the
    Stribeck LUT position in Q16 (index in the high bits, fraction in the low 16).
    ``presliding_k_q23``: PRESLIDING's Dahl gain, Q8.23: the Q31 torque step per tick is
    ``presliding_k_q23 * |dx_q31| >> 23`` times the shape (dx: the estimated speed, Q31, one
    tick of travel); ``2**i * stiffness * speed_fs * T / torque_fs``.
    """

    f_max_q15: int = field(metadata=wire(Int16sl, did=0))
    f_k_q15: int = field(metadata=wire(Int16sl, did=1))
    m_v_q23: int = field(metadata=wire(Int32sl, did=2))
    lut_inv_step: int = field(metadata=wire(Int32sl, did=3))
    lut_inv_shift: int = field(metadata=wire(Int8ul, padding_after=3, did=4))
    presliding_k_q23: int = field(default=0, metadata=wire(Int32sl, did=5))


DirectionStruct = struct_of(DirectionCoefficients)


@dataclass(frozen=True)
class ControllerCoefficients:
    """The parameter block: every number the tick uses besides the LUTs (see SPEC.md)."""

    flags: int = field(metadata=wire(Int16ul, did=0xFE00))
    lut_points: int = field(metadata=wire(Int16ul, did=0xFE01))
    kp_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE02,
        si=gain_q23("kp", speed_gain)))
    ki_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE03,
        si=gain_q23("ki", lambda s: s.period_s * speed_gain(s))))
    kd_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE04,
        si=gain_q23("kd", lambda s: speed_gain(s) / s.period_s)))
    deriv_beta_q31: int = field(metadata=wire(Int32sl, did=0xFE05,
        si=derivative_beta_q31("t_f")))
    lambda1_q31: int = field(metadata=wire(Int32sl, did=0xFE06,
        si=speed_q31("lambda1")))
    lambda2_q31: int = field(metadata=wire(Int32sl, did=0xFE07,
        si=speed_q31("lambda2")))
    tau_g_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE08,
        si=gain_q23("tau_g", lambda s: speed_gain(s) / s.period_s)))
    a_g_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE09,
        si=torque_q31("a_g")))
    omega_g_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE0A,
        si=speed_q31("omega_g")))
    kpos_t_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE0B,
        si=per_tick_q31("kpos")))
    speed_limit_q31: int = field(metadata=wire(Int32sl, did=0xFE0C,
        si=fraction_of_full_scale_q31("speed_limit_rad_s", lambda s: s.speed_fs_rad_s,
                                      lambda raw, s: s.speed_from_q31(raw))))
    torque_limit_q31: int = field(metadata=wire(Int32sl, did=0xFE0D,
        si=fraction_of_full_scale_q31("torque_limit_nm", lambda s: s.torque_fs_nm,
                                      lambda raw, s: s.torque_from_q31(raw))))
    gq_beta_q31: int = field(metadata=wire(Int32sl, did=0xFE0E,
        si=one_pole_q31("loop_bandwidth_hz")))
    lambda_j_q16: int = field(metadata=wire(Int32sl, NON_NEGATIVE, did=0xFE0F,
        si=ticks_q16("lambda_j", lambda s: s.period_s * math.sqrt(s.torque_fs_nm))))
    t_yh_min_q16: int = field(metadata=wire(Int32sl, did=0xFE10,
        si=ticks_q16("t_yh_min_s", lambda s: s.period_s)))
    t_yh_max_q16: int = field(metadata=wire(Int32sl, did=0xFE11,
        si=ticks_q16("t_yh_max_s", lambda s: s.period_s)))
    cw: DirectionCoefficients = field(metadata=wire(DirectionStruct, did=0xFE12))
    ccw: DirectionCoefficients = field(metadata=wire(DirectionStruct, did=0xFE18))


ParamsStruct = struct_of(ControllerCoefficients)

DIRECTIONS = ("cw", "ccw")
"""The per-direction fields of :class:`ControllerCoefficients`."""


def parameter_dids() -> dict[str, int]:
    """Every coefficient's DID from its :func:`wire` declaration, in field order: a scalar by
    its field name, a per-direction one as ``cw.f_max_q15`` (its direction's DID plus its
    own offset)."""
    dids: dict[str, int] = {}
    for f in fields(ControllerCoefficients):
        if f.name in DIRECTIONS:
            dids.update({f"{f.name}.{d.name}": f.metadata["did"] + d.metadata["did"]
                         for d in fields(DirectionCoefficients)})
        else:
            dids[f.name] = f.metadata["did"]
    return dids


def scalar_conversions() -> dict[str, Conversion]:
    """The SI meaning of every scalar coefficient made from one controller parameter, by
    field name in the section's order (``flags``, ``lut_points`` and the per-direction
    friction are built beside the look-up tables they index)."""
    return {f.name: f.metadata["si"] for f in fields(ControllerCoefficients)
            if f.metadata["si"] is not None}


@dataclass(frozen=True)
class ObserverCoefficients:
    """The friction observer as the tick runs it: a discrete linear model of ``states`` states
    (each a signed Q31 of its unit: speeds of full-scale speed, torques of full-scale torque, a
    torque rate of full-scale torque per tick), corrected once per tick with the gyro sample
    and predicted with the command.

    ``measured``: the state the gyro reads; ``disturbance``: the friction estimate's state;
    ``start_mask``: bit i set, state i starts at the gyro's reading when the loop closes (the
    rest at zero). ``bound_q31``: the estimate added to the command is clamped to
    ±bound (Q31 of full-scale torque). ``phi_q23`` (row-major, ``OBSERVER_MAX_STATES`` square),
    ``gamma_prev_q23``, ``gamma_new_q23`` (the previous and this tick's model input, the
    command less the look-up feed-forward) and ``gain_q23`` (per unit of the gyro's
    innovation) are Q8.23; ``rest_gain_q23`` replaces ``gain_q23`` while the axis is held at
    rest (the commanded speed and the base-rate estimate both zero); entries past ``states``
    are zero. ``states`` 0: no observer. ``kd_share_q15``: the share of the coefficients'
    derivative gain the tick runs while OBSERVER is set, Q15 in [0, 1] (32768: all of it):
    the estimate raises the loop's gain beyond the gyro's bandwidth, where the full
    derivative costs more phase than its lead gives (docs/controller.md). A share, not a
    gain, so a written ``kd_t_q23`` reaches the observer's loop too."""

    states: int = 0
    measured: int = 0
    disturbance: int = 0
    start_mask: int = 0
    bound_q31: int = 0
    kd_share_q15: int = KD_SHARE_ONE_Q15
    phi_q23: tuple[int, ...] = (0,) * (OBSERVER_MAX_STATES * OBSERVER_MAX_STATES)
    gamma_prev_q23: tuple[int, ...] = (0,) * OBSERVER_MAX_STATES
    gamma_new_q23: tuple[int, ...] = (0,) * OBSERVER_MAX_STATES
    gain_q23: tuple[int, ...] = (0,) * OBSERVER_MAX_STATES
    rest_gain_q23: tuple[int, ...] = (0,) * OBSERVER_MAX_STATES


@dataclass(frozen=True)
class ObserverDesign:
    """What the observer's model was designed from (informational, as the rest of the design
    record): SI units; ``process_noise`` is the spectral density of the friction's rate of
    change (N²·m²/s³), ``bound_nm`` the estimate's clamp. All zero: no observer designed."""

    inertia_kg_m2: float = 0.0
    gyro_bandwidth_hz: float = 0.0
    gyro_delay_samples: float = 0.0
    actuation_delay_s: float = 0.0
    motor_bandwidth_hz: float = 0.0
    process_noise: float = 0.0
    gyro_noise_rad_s: float = 0.0
    bound_nm: float = 0.0


@dataclass(frozen=True)
class FrictionParams:
    """Segment-model friction of one direction as designed: magnitudes in SI units."""

    f_max: float
    f_k: float
    omega_s: float
    m_v: float


@dataclass(frozen=True)
class DesignRecord:
    """Provenance: the design values the image was built from (informational, not used by
    the tick, which runs on the fixed-point block only)."""

    cw: FrictionParams
    ccw: FrictionParams
    f_yh: float
    lambda_j: float
    presliding_stiffness_cw: float
    """N·m/rad, PRESLIDING's initial stiffness moving cw (and ccw below)."""
    presliding_stiffness_ccw: float
    dahl_exponent: float
    """PRESLIDING's Dahl exponent i (the shape table is v**i)."""
    observer: ObserverDesign = field(default_factory=ObserverDesign)
