"""Controller image format: header, fixed-point parameter block, Q15 LUT sections, CRC-32,
and an optional signature trailer.

Layout (all little-endian; see ``protocol/SPEC.md`` for the field-by-field table)::

    header (36 bytes, ends with a CRC-32 of its first 32 bytes)
    section* : kind u16, length u32, payload[length]
    crc32 u32 : CRC-32 (IEEE 802.3, as zlib.crc32) of every preceding byte but the header CRC
    -- image_length (header) ends here; the image proper is what its CRC covers --
    trailer (optional, MCUboot-style TLV area): magic u16, total u16, then
        type u16, length u16, value[length] ...  (key hash, Ed25519 signature)

The trailer follows the image CRC, so signing appends bytes without changing one byte of the
image (nor its CRC, the identity the drive reports), and a parser that checks only the CRCs
finds the end of the whole thing from ``image_length`` and the trailer's ``total``.

Checks are ordered so that each failure class gets its own error: a short buffer or a header
that declares more bytes than present is *truncated*; any flipped bit is caught by the header CRC
or the image CRC (*corrupt*); a well-formed image of another format version is *version*;
declared lengths that disagree with each other are *layout*; values the tick cannot run with
are *value*. Pure: no I/O.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, field, fields
from typing import Any

from construct import (
    Array,
    Bytes,
    ConstructError,
    Float64l,
    Int8ul,
    Int16sl,
    Int16ul,
    Int32sl,
    Int32ul,
    Padding,
    Struct,
)

from protocol.scaling import INT32_MAX, Q15_FRAC_BITS, Scalings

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
TRAILER_MAGIC = 0x6907
"""MCUboot's IMAGE_TLV_INFO_MAGIC: the unprotected TLV area that follows the image."""
TRAILER_INFO_SIZE = 4
TLV_HEADER_SIZE = 4


class TlvType(enum.IntEnum):
    """Trailer entries (MCUboot's type numbers); each may appear once, others are refused."""

    KEYHASH = 0x01
    """SHA-256 of the signer's raw 32-byte Ed25519 public key (names the key)."""
    ED25519 = 0x24
    """Ed25519 signature (64 bytes) of SHA-256(image bytes 0 .. image_length-1)."""


TLV_LENGTHS = {TlvType.KEYHASH: 32, TlvType.ED25519: 64}


class FeatureFlag(enum.IntFlag):
    """Independently switchable additions to the eq 13 PID (image ``flags`` field); what each
    does: :data:`FEATURE_DOCS`."""

    FEEDFORWARD = 0x0001
    STATIC_ZONE = 0x0002
    VARIABLE_INTEGRAL = 0x0004
    INCOMPLETE_DERIVATIVE = 0x0008
    ACCEL_FEEDBACK = 0x0010
    ANTI_WINDUP = 0x0020
    BASE_RELATIVE = 0x0040
    PRESLIDING = 0x0080
    BASE_DIRECT = 0x0100
    OBSERVER = 0x0200

    @classmethod
    def fcpid(cls) -> FeatureFlag:
        """The paper's FCPID: every addition of eqs 2-18, with the static zone (eqs 11-12)
        and the base-relative feed-forward speed."""
        return (cls.FEEDFORWARD | cls.STATIC_ZONE | cls.VARIABLE_INTEGRAL
                | cls.INCOMPLETE_DERIVATIVE | cls.ACCEL_FEEDBACK | cls.ANTI_WINDUP
                | cls.BASE_RELATIVE)

    @classmethod
    def fcpid_presliding(cls) -> FeatureFlag:
        """The paper's design with the pre-sliding feed-forward in place of the static zone,
        and the direct base-rate path."""
        return (cls.fcpid() & ~cls.STATIC_ZONE) | cls.PRESLIDING | cls.BASE_DIRECT

    @classmethod
    def fcpid_observer(cls) -> FeatureFlag:
        """Beyond the paper: the eq 13 PID (its integral replaced by the observer's estimate)
        with the friction observer, and of the look-up feed-forward the parts an ablation
        keeps: the pre-sliding state on the base-relative speed, the base rate subtracted
        after G_q (docs/controller.md, "The friction observer")."""
        return (cls.OBSERVER | cls.FEEDFORWARD | cls.PRESLIDING | cls.BASE_RELATIVE
                | cls.BASE_DIRECT)

    @classmethod
    def every(cls) -> FeatureFlag:
        """Every defined bit (what an image may set)."""
        return cls(sum(cls))

    @classmethod
    def pid_baseline(cls) -> FeatureFlag:
        """Every addition off: the traditional PID of eq 13."""
        return cls(0)


FEATURE_DOCS: dict[FeatureFlag, str] = {
    FeatureFlag.FEEDFORWARD: "friction feed-forward from the reference (Fig. 1b), dynamic zone "
                             "eq 7",
    FeatureFlag.STATIC_ZONE: "static-zone sigmoid (eqs 2-6) for t <= t_yh after start-up "
                             "(eqs 11-12)",
    FeatureFlag.VARIABLE_INTEGRAL: "variable-speed integral (eqs 14-15)",
    FeatureFlag.INCOMPLETE_DERIVATIVE: "first-order filtered derivative (eq 16, recursive form)",
    FeatureFlag.ACCEL_FEEDBACK: "nonlinear acceleration negative feedback (eq 17)",
    FeatureFlag.ANTI_WINDUP: "integrator clamped to the torque limit and frozen while the "
                             "output saturates",
    FeatureFlag.BASE_RELATIVE: "feed-forward on the speed relative to the base: the reference "
                               "minus the base rate the drive estimates from gyro and encoder "
                               "(friction acts on the relative speed; Exp. 3)",
    FeatureFlag.PRESLIDING: "beyond the paper: in place of the static zone, a pre-sliding state "
                            "driven by the estimated speed's travel (a Dahl law bounded by eq 7 "
                            "at the estimated speed), continuous through reversals",
    FeatureFlag.BASE_DIRECT: "with base_relative: the base-rate estimate is subtracted after "
                             "G_q, not passed through it (a measurement, not a command the "
                             "closed loop still has to follow, so G_q's lag is not added to "
                             "the estimator's own)",
    FeatureFlag.OBSERVER: "beyond the paper: a discrete disturbance observer (the axis's "
                          "inertia, motor, actuation delay and gyro in its model, a "
                          "steady-state Kalman gain) estimates the friction the look-up "
                          "feed-forward leaves, and its bounded estimate is added to the "
                          "command in speed and position mode",
}
"""What each feature flag does (the params reference, docs/controller.md, quotes it)."""

FEATURE_PRESETS: dict[str, FeatureFlag] = {
    "pid": FeatureFlag.pid_baseline(),
    "fcpid": FeatureFlag.fcpid(),
    "fcpid-presliding": FeatureFlag.fcpid_presliding(),
    "fcpid-observer": FeatureFlag.fcpid_observer(),
}
"""The controller presets by the name a user gives (``--controller``): the eq 13 baseline,
the paper's FCPID as printed, and the paper's design with the pre-sliding feed-forward in
place of the static zone (beyond the paper). One image holds what all three need; they
differ only in its ``flags``."""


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


class ImageError(ValueError):
    """Base of every image refusal; ``code`` is a stable short identifier."""

    code = "image"


class ImageTruncatedError(ImageError):
    """Fewer bytes than the header needs, or than it declares."""

    code = "truncated"


class ImageCrcError(ImageError):
    """Header CRC or image CRC mismatch: the bytes were altered."""

    code = "crc"


class ImageMagicError(ImageError):
    """Not a controller image at all."""

    code = "magic"


class ImageVersionError(ImageError):
    """A valid image of a format version this drive does not run."""

    code = "version"


class ImageLayoutError(ImageError):
    """Declared lengths or sections are inconsistent with each other."""

    code = "layout"


class ImageValueError(ImageError):
    """Fields decode but hold values the controller cannot run with."""

    code = "value"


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


def wire(subcon: Any, rule: str | None = None, padding_after: int = 0) -> dict[str, Any]:
    """The metadata of a coefficient field: its wire format (a construct, little-endian),
    the rule :func:`validate_coefficients` (and the C parser) check it against, and the
    padding bytes after it. The section's struct is derived from these (:func:`struct_of`)."""
    return {"wire": subcon, "rule": rule, "padding_after": padding_after}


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

    f_max_q15: int = field(metadata=wire(Int16sl))
    f_k_q15: int = field(metadata=wire(Int16sl))
    m_v_q23: int = field(metadata=wire(Int32sl))
    lut_inv_step: int = field(metadata=wire(Int32sl))
    lut_inv_shift: int = field(metadata=wire(Int8ul, padding_after=3))
    presliding_k_q23: int = field(default=0, metadata=wire(Int32sl))


DirectionStruct = struct_of(DirectionCoefficients)


@dataclass(frozen=True)
class ControllerCoefficients:
    """The parameter block: every number the tick uses besides the LUTs (see SPEC.md)."""

    flags: int = field(metadata=wire(Int16ul))
    lut_points: int = field(metadata=wire(Int16ul))
    kp_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    ki_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    kd_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    deriv_beta_q31: int = field(metadata=wire(Int32sl))
    lambda1_q31: int = field(metadata=wire(Int32sl))
    lambda2_q31: int = field(metadata=wire(Int32sl))
    tau_g_t_q23: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    a_g_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    omega_g_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    kpos_t_q31: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    speed_limit_q31: int = field(metadata=wire(Int32sl))
    torque_limit_q31: int = field(metadata=wire(Int32sl))
    gq_beta_q31: int = field(metadata=wire(Int32sl))
    lambda_j_q16: int = field(metadata=wire(Int32sl, NON_NEGATIVE))
    t_yh_min_q16: int = field(metadata=wire(Int32sl))
    t_yh_max_q16: int = field(metadata=wire(Int32sl))
    cw: DirectionCoefficients = field(metadata=wire(DirectionStruct))
    ccw: DirectionCoefficients = field(metadata=wire(DirectionStruct))


ParamsStruct = struct_of(ControllerCoefficients)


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


@dataclass(frozen=True)
class ControllerImage:
    """A complete controller image, decoded. ``to_bytes`` and ``parse_image`` are inverses."""

    header: ImageHeader
    coefficients: ControllerCoefficients
    stribeck_cw: tuple[int, ...]
    stribeck_ccw: tuple[int, ...]
    sigmoid: tuple[int, ...]
    design: DesignRecord
    presliding_shape: tuple[int, ...]
    """PRESLIDING's Dahl shape h(v) = v**i over v in [0, 1], lut_points entries, Q15."""
    observer: ObserverCoefficients = field(default_factory=ObserverCoefficients)
    _encoded: bytes = field(default=b"", compare=False, repr=False)

    def to_bytes(self) -> bytes:
        """Serialise to the wire/flash layout, CRCs included."""
        return build_image(self)

    @property
    def crc32(self) -> int:
        """The image CRC-32 (the last four bytes of the encoding)."""
        data = self._encoded or self.to_bytes()
        return int.from_bytes(data[-CRC_SIZE:], "little")

    @property
    def flags(self) -> FeatureFlag:
        """The feature switches of the parameter block."""
        return FeatureFlag(self.coefficients.flags)


def _direction_dict(d: DirectionCoefficients) -> dict[str, int]:
    return {
        "f_max_q15": d.f_max_q15,
        "f_k_q15": d.f_k_q15,
        "m_v_q23": d.m_v_q23,
        "lut_inv_step": d.lut_inv_step,
        "lut_inv_shift": d.lut_inv_shift,
        "presliding_k_q23": d.presliding_k_q23,
    }


def _section(kind: SectionKind, payload: bytes) -> bytes:
    return SectionHeaderStruct.build({"kind": int(kind), "length": len(payload)}) + payload


def build_image(image: ControllerImage) -> bytes:
    """Encode ``image``; raises :class:`ImageValueError` if a field cannot be represented."""
    c = image.coefficients
    n = c.lut_points
    shape = image.presliding_shape
    for name, table in (
        ("stribeck_cw", image.stribeck_cw),
        ("stribeck_ccw", image.stribeck_ccw),
        ("sigmoid", image.sigmoid),
        ("presliding_shape", shape),
    ):
        if len(table) != n:
            raise ImageValueError(f"{name} has {len(table)} entries, lut_points is {n}")
    params = dict(vars(c))
    params["cw"] = _direction_dict(c.cw)
    params["ccw"] = _direction_dict(c.ccw)
    design = {**vars(image.design), "cw": vars(image.design.cw),
              "ccw": vars(image.design.ccw), "observer": vars(image.design.observer)}
    observer = vars(image.observer)
    try:
        body = b"".join(
            (
                _section(SectionKind.PARAMS, ParamsStruct.build(params)),
                _section(SectionKind.LUT_STRIBECK_CW, Array(n, Int16sl).build(image.stribeck_cw)),
                _section(SectionKind.LUT_STRIBECK_CCW, Array(n, Int16sl).build(image.stribeck_ccw)),
                _section(SectionKind.LUT_SIGMOID, Array(n, Int16sl).build(image.sigmoid)),
                _section(SectionKind.DESIGN, DesignStruct.build(design)),
                _section(SectionKind.LUT_PRESLIDING, Array(n, Int16sl).build(shape)),
                _section(SectionKind.OBSERVER, ObserverStruct.build(observer)),
            )
        )
    except ConstructError as exc:
        raise ImageValueError(f"field out of range for its wire type: {exc}") from exc
    h = image.header
    header_fields = {
        "magic": IMAGE_MAGIC,
        "format_version": h.format_version,
        "header_size": HEADER_SIZE,
        "hardware_id": h.hardware_id,
        "axis_id": h.axis_id,
        "image_length": HEADER_SIZE + len(body) + CRC_SIZE,
        "period_ns": h.period_ns,
        "speed_fs_urad_s": h.speed_fs_urad_s,
        "torque_fs_unm": h.torque_fs_unm,
        "section_count": len(SectionKind),
        "security_counter": h.security_counter,
        "header_crc32": 0,
    }
    try:
        provisional = HeaderStruct.build(header_fields)
    except ConstructError as exc:
        raise ImageValueError(f"header field out of range: {exc}") from exc
    header_fields["header_crc32"] = zlib.crc32(provisional[: HEADER_SIZE - CRC_SIZE])
    data = HeaderStruct.build(header_fields) + body
    return data + image_crc32(data).to_bytes(CRC_SIZE, "little")


def image_crc32(data: bytes) -> int:
    """The image CRC of ``data`` (an image up to, not including, its last four bytes): CRC-32
    of the header's first 32 bytes and then every byte after the header. The header CRC field
    stays out, so the image CRC sees every header field (a CRC over a block followed by that
    block's own CRC would be the same constant for any block)."""
    return zlib.crc32(data[HEADER_SIZE:], zlib.crc32(data[:HEADER_SIZE - CRC_SIZE]))


def parse_header(data: bytes) -> ImageHeader:
    """Decode and verify only the header (for compatibility checks before a transfer)."""
    if len(data) < HEADER_SIZE:
        raise ImageTruncatedError(
            f"image is {len(data)} bytes, shorter than the {HEADER_SIZE}-byte header"
        )
    hdr = HeaderStruct.parse(data[:HEADER_SIZE])
    computed = zlib.crc32(data[: HEADER_SIZE - CRC_SIZE])
    if computed != hdr.header_crc32:
        raise ImageCrcError(
            f"header CRC mismatch: stored 0x{hdr.header_crc32:08x}, computed 0x{computed:08x}"
        )
    if hdr.magic != IMAGE_MAGIC:
        raise ImageMagicError(f"magic is {hdr.magic!r}, expected {IMAGE_MAGIC!r}")
    if hdr.format_version != FORMAT_VERSION:
        raise ImageVersionError(
            f"format version {hdr.format_version} is not supported (this drive runs "
            f"version {FORMAT_VERSION})"
        )
    if hdr.header_size != HEADER_SIZE:
        raise ImageLayoutError(f"header_size {hdr.header_size} != {HEADER_SIZE}")
    if hdr.period_ns == 0 or hdr.speed_fs_urad_s == 0 or hdr.torque_fs_unm == 0:
        raise ImageValueError("period and full-scale speed and torque must be non-zero")
    return ImageHeader(
        hardware_id=hdr.hardware_id,
        axis_id=hdr.axis_id,
        period_ns=hdr.period_ns,
        speed_fs_urad_s=hdr.speed_fs_urad_s,
        torque_fs_unm=hdr.torque_fs_unm,
        format_version=hdr.format_version,
        security_counter=hdr.security_counter,
    )


def _split_sections(body: bytes, count: int) -> dict[SectionKind, bytes]:
    sections: dict[SectionKind, bytes] = {}
    offset = 0
    for _ in range(count):
        if offset + SECTION_HEADER_SIZE > len(body):
            raise ImageLayoutError("section table runs past the end of the image")
        sh = SectionHeaderStruct.parse(body[offset : offset + SECTION_HEADER_SIZE])
        offset += SECTION_HEADER_SIZE
        if offset + sh.length > len(body):
            raise ImageLayoutError(f"section kind {sh.kind} runs past the end of the image")
        try:
            kind = SectionKind(sh.kind)
        except ValueError:
            raise ImageLayoutError(f"unknown section kind {sh.kind}") from None
        if kind in sections:
            raise ImageLayoutError(f"section {kind.name} appears twice")
        sections[kind] = body[offset : offset + sh.length]
        offset += sh.length
    if offset != len(body):
        raise ImageLayoutError(f"{len(body) - offset} bytes after the last section")
    missing = set(SectionKind) - set(sections)
    if missing:
        raise ImageLayoutError("missing sections: " + ", ".join(k.name for k in sorted(missing)))
    return sections


def _expect_length(kind: SectionKind, payload: bytes, expected: int) -> None:
    if len(payload) != expected:
        raise ImageLayoutError(f"section {kind.name} is {len(payload)} bytes, expected {expected}")


def validate_coefficients(c: ControllerCoefficients, tables: dict[str, tuple[int, ...]]) -> None:
    """Refuse (ImageValueError) coefficients and tables the tick cannot run with."""
    q31_one = INT32_MAX
    problems = []
    if c.flags & ~int(FeatureFlag.every()):
        problems.append(f"unknown feature flag bits 0x{c.flags & ~int(FeatureFlag.every()):04x}")
    if not 0 < c.torque_limit_q31 <= q31_one:
        problems.append("torque_limit_q31 must be in (0, 1]")
    if not 0 < c.speed_limit_q31 <= q31_one:
        problems.append("speed_limit_q31 must be in (0, 1]")
    for name in ("deriv_beta_q31", "gq_beta_q31"):
        if not 0 < getattr(c, name) <= q31_one:
            problems.append(f"{name} must be in (0, 1]")
    if not 0 <= c.lambda1_q31 < c.lambda2_q31:
        problems.append("need 0 <= lambda1 < lambda2")
    if not (1 << 16) <= c.t_yh_min_q16 <= c.t_yh_max_q16:
        problems.append("need 1 tick <= t_yh_min <= t_yh_max")
    for name in non_negative_coefficients():
        if getattr(c, name) < 0:
            problems.append(f"{name} must not be negative")
    for label, d in (("cw", c.cw), ("ccw", c.ccw)):
        if not 0 <= d.f_k_q15 <= d.f_max_q15:
            problems.append(f"{label}: need 0 <= f_k <= f_max")
        if d.m_v_q23 < 0 or d.lut_inv_step <= 0 or not 0 <= d.lut_inv_shift <= 62:
            problems.append(f"{label}: bad viscous slope or LUT index scale")
        if d.presliding_k_q23 < 0:
            problems.append(f"{label}: presliding_k_q23 must not be negative")
    for name, table in tables.items():
        if any(v < 0 for v in table):
            problems.append(f"{name} LUT holds negative entries (tables are magnitudes)")
    for name in ("sigmoid", "presliding_shape"):
        if any(v > (1 << Q15_FRAC_BITS) - 1 for v in tables[name]):
            problems.append(f"{name} LUT exceeds 1.0")
    if problems:
        raise ImageValueError("; ".join(problems))


def validate_observer(o: ObserverCoefficients, c: ControllerCoefficients) -> None:
    """Refuse (ImageValueError) an observer section the tick cannot run: its layout must name
    states it has, every entry past ``states`` must be zero, and an image with the OBSERVER
    flag needs an observer of at least two states and a bound in (0, 1]."""
    n, m = o.states, OBSERVER_MAX_STATES
    problems = []
    if not 0 <= n <= m:
        problems.append(f"observer states {n} outside 0..{m}")
        n = m
    lengths = {"phi_q23": m * m, "gamma_prev_q23": m, "gamma_new_q23": m, "gain_q23": m,
               "rest_gain_q23": m}
    for name, length in lengths.items():
        if len(getattr(o, name)) != length:
            problems.append(f"observer {name} has {len(getattr(o, name))} entries, not {length}")
    if problems:
        raise ImageValueError("; ".join(problems))
    used = [(i, j) for i in range(n) for j in range(n)]
    if any(o.phi_q23[i * m + j] for i in range(m) for j in range(m) if (i, j) not in used) or \
            any(v for name in ("gamma_prev_q23", "gamma_new_q23", "gain_q23", "rest_gain_q23")
                for v in getattr(o, name)[n:]):
        problems.append("observer entries past its states must be zero")
    if o.start_mask >> n:
        problems.append("observer start_mask names states it does not have")
    if n and not (o.measured < n and o.disturbance < n and o.measured != o.disturbance):
        problems.append("observer measured and disturbance states must be two of its states")
    if not 0 <= o.bound_q31 <= INT32_MAX:
        problems.append("observer bound must be in [0, 1]")
    if not 0 <= o.kd_share_q15 <= KD_SHARE_ONE_Q15:
        problems.append("observer kd share must be in [0, 1]")
    if c.flags & FeatureFlag.OBSERVER and (n < 2 or o.bound_q31 == 0):
        problems.append("the OBSERVER flag needs an observer of two states or more and a "
                        "non-zero bound")
    if problems:
        raise ImageValueError("; ".join(problems))


@dataclass(frozen=True)
class ImageTrailer:
    """The signature trailer after the image CRC (see :class:`TlvType`)."""

    key_hash: bytes | None
    signature: bytes | None
    size: int
    """Bytes of the trailer, its 4-byte info header included."""


def parse_trailer(trailer: bytes) -> ImageTrailer:
    """Decode the bytes after the image CRC (exactly those bytes); ImageTruncatedError when
    they stop short of what they declare, ImageLayoutError for anything malformed."""
    magic = TRAILER_MAGIC.to_bytes(2, "little")
    if len(trailer) < TRAILER_INFO_SIZE:
        if trailer[:2] == magic[:len(trailer)]:  # the start of a trailer, cut short
            raise ImageTruncatedError(f"signature trailer cut after {len(trailer)} bytes")
        raise ImageLayoutError(f"{len(trailer)} bytes beyond the declared image length are not "
                               "a signature trailer")
    found, total = struct.unpack_from("<HH", trailer)
    if found != TRAILER_MAGIC:
        raise ImageLayoutError(f"{len(trailer)} bytes beyond the declared image length are not "
                               f"a signature trailer (magic 0x{found:04x})")
    if total < TRAILER_INFO_SIZE:
        raise ImageLayoutError(f"signature trailer total {total} is too small")
    if total > len(trailer):
        raise ImageTruncatedError(f"signature trailer declares {total} bytes, only "
                                  f"{len(trailer)} present")
    if total < len(trailer):
        raise ImageLayoutError(f"{len(trailer) - total} bytes after the signature trailer")
    entries: dict[TlvType, bytes] = {}
    offset = TRAILER_INFO_SIZE
    while offset < total:
        if offset + TLV_HEADER_SIZE > total:
            raise ImageLayoutError("trailer entry header runs past the trailer")
        kind_raw, length = struct.unpack_from("<HH", trailer, offset)
        offset += TLV_HEADER_SIZE
        try:
            kind = TlvType(kind_raw)
        except ValueError:
            raise ImageLayoutError(f"unknown trailer entry type 0x{kind_raw:02x}") from None
        if kind in entries:
            raise ImageLayoutError(f"trailer entry {kind.name} appears twice")
        if length != TLV_LENGTHS[kind]:
            raise ImageLayoutError(f"trailer entry {kind.name} is {length} bytes, expected "
                                   f"{TLV_LENGTHS[kind]}")
        if offset + length > total:
            raise ImageLayoutError(f"trailer entry {kind.name} runs past the trailer")
        entries[kind] = trailer[offset:offset + length]
        offset += length
    if TlvType.ED25519 in entries and TlvType.KEYHASH not in entries:
        raise ImageLayoutError("a signature without the key hash that names its key")
    return ImageTrailer(entries.get(TlvType.KEYHASH), entries.get(TlvType.ED25519), total)


def build_trailer(key_hash: bytes, signature: bytes) -> bytes:
    """The trailer of a signed image: KEYHASH then ED25519."""
    entries = ((TlvType.KEYHASH, key_hash), (TlvType.ED25519, signature))
    for kind, value in entries:
        if len(value) != TLV_LENGTHS[kind]:
            raise ImageValueError(f"{kind.name} must be {TLV_LENGTHS[kind]} bytes")
    body = b"".join(struct.pack("<HH", kind, len(value)) + value for kind, value in entries)
    return struct.pack("<HH", TRAILER_MAGIC, TRAILER_INFO_SIZE + len(body)) + body


def split_image(data: bytes) -> tuple[bytes, bytes]:
    """(the image proper, the bytes after its CRC), cut where the header's ``image_length``
    says. Checks only what the cut needs: the header (:func:`parse_header`) and the length."""
    data = bytes(data)
    parse_header(data)
    length = HeaderStruct.parse(data[:HEADER_SIZE]).image_length
    if length > len(data):
        raise ImageTruncatedError(f"header declares {length} bytes, only {len(data)} present")
    if length < HEADER_SIZE + CRC_SIZE:
        raise ImageLayoutError(f"declared image length {length} is too small")
    return data[:length], data[length:]


def image_trailer(data: bytes) -> ImageTrailer | None:
    """The signature trailer of an image file or slot (None when there is none)."""
    _, trailer = split_image(data)
    return parse_trailer(trailer) if trailer else None


def parse_image(data: bytes) -> ControllerImage:
    """Decode and verify a complete image (a signature trailer after it is checked for form
    only: :mod:`protocol.signing` verifies it); raises a specific :class:`ImageError`."""
    data, trailer = split_image(data)
    hdr = parse_header(data)
    stored = int.from_bytes(data[-CRC_SIZE:], "little")
    computed = image_crc32(data[:-CRC_SIZE])
    if stored != computed:
        raise ImageCrcError(f"image CRC mismatch: stored 0x{stored:08x}, computed 0x{computed:08x}")
    if trailer:
        parse_trailer(trailer)
    raw_hdr = HeaderStruct.parse(data[:HEADER_SIZE])
    sections = _split_sections(data[HEADER_SIZE:-CRC_SIZE], raw_hdr.section_count)
    _expect_length(SectionKind.PARAMS, sections[SectionKind.PARAMS], ParamsStruct.sizeof())
    _expect_length(SectionKind.DESIGN, sections[SectionKind.DESIGN], DesignStruct.sizeof())
    _expect_length(SectionKind.OBSERVER, sections[SectionKind.OBSERVER], ObserverStruct.sizeof())
    p = ParamsStruct.parse(sections[SectionKind.PARAMS])
    n = p.lut_points
    if not 2 <= n <= MAX_LUT_POINTS:
        raise ImageValueError(f"lut_points {n} outside 2..{MAX_LUT_POINTS}")
    tables: dict[str, tuple[int, ...]] = {}
    for kind, name in (
        (SectionKind.LUT_STRIBECK_CW, "stribeck_cw"),
        (SectionKind.LUT_STRIBECK_CCW, "stribeck_ccw"),
        (SectionKind.LUT_SIGMOID, "sigmoid"),
        (SectionKind.LUT_PRESLIDING, "presliding_shape"),
    ):
        _expect_length(kind, sections[kind], 2 * n)
        tables[name] = tuple(Array(n, Int16sl).parse(sections[kind]))

    def direction(container: object) -> DirectionCoefficients:
        return DirectionCoefficients(
            **{k: getattr(container, k) for k in DirectionCoefficients.__dataclass_fields__}
        )

    fields = {k: getattr(p, k) for k in ControllerCoefficients.__dataclass_fields__}
    fields["cw"] = direction(p.cw)
    fields["ccw"] = direction(p.ccw)
    coefficients = ControllerCoefficients(**fields)
    validate_coefficients(coefficients, tables)
    raw_observer = ObserverStruct.parse(sections[SectionKind.OBSERVER])
    observer = ObserverCoefficients(**{
        k: (tuple(v) if isinstance(v, list) else v) for k, v in raw_observer.items()
        if k in ObserverCoefficients.__dataclass_fields__})
    validate_observer(observer, coefficients)
    d = DesignStruct.parse(sections[SectionKind.DESIGN])

    def friction(container: object) -> FrictionParams:
        return FrictionParams(
            **{k: getattr(container, k) for k in FrictionParams.__dataclass_fields__}
        )

    design = DesignRecord(
        cw=friction(d.cw), ccw=friction(d.ccw),
        observer=ObserverDesign(**{k: getattr(d.observer, k)
                                   for k in ObserverDesign.__dataclass_fields__}),
        **{k: getattr(d, k) for k in DesignRecord.__dataclass_fields__
           if k not in ("cw", "ccw", "observer")})
    return ControllerImage(
        header=hdr,
        coefficients=coefficients,
        stribeck_cw=tables["stribeck_cw"],
        stribeck_ccw=tables["stribeck_ccw"],
        sigmoid=tables["sigmoid"],
        design=design,
        presliding_shape=tables["presliding_shape"],
        observer=observer,
        _encoded=data,
    )
