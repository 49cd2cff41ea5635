"""Encoding and decoding a whole image: :class:`ControllerImage`, :func:`build_image`,
:func:`parse_image` (every check in order, each failure its own class) and the checks of
the values the tick runs."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

from construct import (
    Array,
    ConstructError,
    Int16sl,
)

from protocol.image.errors import (
    ImageCrcError,
    ImageLayoutError,
    ImageMagicError,
    ImageTruncatedError,
    ImageValueError,
    ImageVersionError,
)
from protocol.image.features import FeatureFlag
from protocol.image.layout import (
    CRC_SIZE,
    FORMAT_VERSION,
    HEADER_SIZE,
    IMAGE_MAGIC,
    KD_SHARE_ONE_Q15,
    MAX_LUT_POINTS,
    OBSERVER_MAX_STATES,
    SECTION_HEADER_SIZE,
    ControllerCoefficients,
    DesignRecord,
    DesignStruct,
    DirectionCoefficients,
    FrictionParams,
    HeaderStruct,
    ImageHeader,
    ObserverCoefficients,
    ObserverDesign,
    ObserverStruct,
    ParamsStruct,
    SectionHeaderStruct,
    SectionKind,
    non_negative_coefficients,
)
from protocol.image.trailer import ImageTrailer, parse_trailer
from protocol.scaling import INT32_MAX, Q15_FRAC_BITS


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
    tables = _parse_tables(sections, p.lut_points)
    coefficients = _coefficients_of(p)
    validate_coefficients(coefficients, tables)
    raw_observer = ObserverStruct.parse(sections[SectionKind.OBSERVER])
    observer = ObserverCoefficients(**{
        k: (tuple(v) if isinstance(v, list) else v) for k, v in raw_observer.items()
        if k in ObserverCoefficients.__dataclass_fields__})
    validate_observer(observer, coefficients)
    return ControllerImage(
        header=hdr,
        coefficients=coefficients,
        stribeck_cw=tables["stribeck_cw"],
        stribeck_ccw=tables["stribeck_ccw"],
        sigmoid=tables["sigmoid"],
        design=_design_of(DesignStruct.parse(sections[SectionKind.DESIGN])),
        presliding_shape=tables["presliding_shape"],
        observer=observer,
        _encoded=data,
    )


def _parse_tables(sections: dict[SectionKind, bytes], n: int) -> dict[str, tuple[int, ...]]:
    """The four Q15 look-up tables of ``n`` points each (ImageValueError for an ``n``
    outside 2..MAX_LUT_POINTS, ImageLayoutError for a section of another length)."""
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
    return tables


def _coefficients_of(p: Any) -> ControllerCoefficients:
    """The parameter block's dataclass from its parsed construct container."""

    def direction(container: object) -> DirectionCoefficients:
        return DirectionCoefficients(
            **{k: getattr(container, k) for k in DirectionCoefficients.__dataclass_fields__}
        )

    fields = {k: getattr(p, k) for k in ControllerCoefficients.__dataclass_fields__}
    fields["cw"] = direction(p.cw)
    fields["ccw"] = direction(p.ccw)
    return ControllerCoefficients(**fields)


def _design_of(d: Any) -> DesignRecord:
    """The DESIGN section's record from its parsed construct container."""

    def friction(container: object) -> FrictionParams:
        return FrictionParams(
            **{k: getattr(container, k) for k in FrictionParams.__dataclass_fields__}
        )

    return DesignRecord(
        cw=friction(d.cw), ccw=friction(d.ccw),
        observer=ObserverDesign(**{k: getattr(d.observer, k)
                                   for k in ObserverDesign.__dataclass_fields__}),
        **{k: getattr(d, k) for k in DesignRecord.__dataclass_fields__
           if k not in ("cw", "ccw", "observer")})
