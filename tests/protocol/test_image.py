"""Image codec: round trip, and a distinct refusal for each kind of damage."""

from __future__ import annotations

import struct
import zlib
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.image import (
    CRC_SIZE,
    FORMAT_VERSION,
    HEADER_SIZE,
    OBSERVER_MAX_STATES,
    ControllerImage,
    FeatureFlag,
    ImageCrcError,
    ImageError,
    ImageLayoutError,
    ImageMagicError,
    ImageTruncatedError,
    ImageValueError,
    ImageVersionError,
    ObserverCoefficients,
    ObserverDesign,
    ObserverStruct,
    build_image,
    image_crc32,
    parse_image,
    validate_observer,
)
from protocol.scaling import INT32_MAX, INT32_MIN


def test_round_trip_is_identity(fcpid_image: ControllerImage) -> None:
    data = fcpid_image.to_bytes()
    parsed = parse_image(data)
    assert parsed == fcpid_image
    assert parsed.to_bytes() == data
    assert parsed.crc32 == image_crc32(data[:-CRC_SIZE])


def test_the_image_crc_sees_every_header_field(fcpid_image: ControllerImage) -> None:
    """A CRC over a block followed by that block's own CRC is one constant for any block:
    the image CRC leaves the header CRC out, so it changes with every header field."""
    crcs = {replace(fcpid_image, header=replace(fcpid_image.header, security_counter=n),
                    _encoded=b"").crc32 for n in range(4)}
    assert len(crcs) == 4
    data = fcpid_image.to_bytes()
    assert image_crc32(data[:-CRC_SIZE]) == zlib.crc32(
        data[:HEADER_SIZE - CRC_SIZE] + data[HEADER_SIZE:-CRC_SIZE])


def test_every_single_bit_flip_is_refused_as_crc(fcpid_image: ControllerImage) -> None:
    data = bytearray(fcpid_image.to_bytes())
    for bit in range(len(data) * 8):
        data[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ImageCrcError):
            parse_image(bytes(data))
        data[bit // 8] ^= 1 << (bit % 8)


def test_every_truncation_is_refused_as_truncated(fcpid_image: ControllerImage) -> None:
    data = fcpid_image.to_bytes()
    for length in range(len(data)):
        with pytest.raises(ImageTruncatedError):
            parse_image(data[:length])


def _reseal(data: bytearray) -> bytes:
    """Recompute both CRCs so only the intended inconsistency remains."""
    data[HEADER_SIZE - CRC_SIZE:HEADER_SIZE] = struct.pack(
        "<I", zlib.crc32(bytes(data[:HEADER_SIZE - CRC_SIZE])))
    data[-CRC_SIZE:] = struct.pack("<I", image_crc32(bytes(data[:-CRC_SIZE])))
    return bytes(data)


def test_wrong_version_is_refused_as_version(fcpid_image: ControllerImage) -> None:
    # 1: no security counter or trailer; 2: no pre-sliding; 3: no observer; 4: no observer
    # derivative; 6: not yet
    for version in (1, 2, 3, 4, 6):
        header = replace(fcpid_image.header, format_version=version)
        data = build_image(replace(fcpid_image, header=header))
        with pytest.raises(ImageVersionError, match=f"format version {version}"):
            parse_image(data)


def test_wrong_magic(fcpid_image: ControllerImage) -> None:
    data = bytearray(fcpid_image.to_bytes())
    data[0:4] = b"NOPE"
    with pytest.raises(ImageMagicError):
        parse_image(_reseal(data))


def test_trailing_bytes_are_a_layout_error(fcpid_image: ControllerImage) -> None:
    with pytest.raises(ImageLayoutError, match="beyond the declared"):
        parse_image(fcpid_image.to_bytes() + b"\0")


def test_inconsistent_section_length_is_a_layout_error(fcpid_image: ControllerImage) -> None:
    data = bytearray(fcpid_image.to_bytes())
    kind, length = struct.unpack_from("<HI", data, HEADER_SIZE)
    struct.pack_into("<HI", data, HEADER_SIZE, kind, length + 2)
    with pytest.raises(ImageLayoutError):
        parse_image(_reseal(data))


def test_values_the_tick_cannot_run_are_refused(fcpid_image: ControllerImage) -> None:
    bad = replace(fcpid_image.coefficients, lambda1_q31=10, lambda2_q31=5)
    with pytest.raises(ImageValueError, match="lambda1 < lambda2"):
        parse_image(build_image(replace(fcpid_image, coefficients=bad)))
    with pytest.raises(ImageValueError, match="entries"):
        build_image(replace(fcpid_image, sigmoid=fcpid_image.sigmoid[:-1]))


def test_error_classes_are_distinct() -> None:
    codes = {cls.code for cls in (ImageTruncatedError, ImageCrcError, ImageMagicError,
                                  ImageVersionError, ImageLayoutError, ImageValueError)}
    assert len(codes) == 6


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_random_corruption_is_always_refused_cleanly(fcpid_image: ControllerImage,
                                                     data: st.DataObject) -> None:
    original = fcpid_image.to_bytes()
    image = bytearray(original)
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(image) - 1))
        image[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, 3))
    candidate = bytes(image[: len(image) - cut]) if cut else bytes(image)
    if candidate == original:
        assert parse_image(candidate) == fcpid_image
        return
    with pytest.raises(ImageError):
        parse_image(candidate)


def test_every_feature_flag_says_what_it_does() -> None:
    from protocol.image import FEATURE_DOCS, FeatureFlag

    assert set(FEATURE_DOCS) == set(FeatureFlag) and all(FEATURE_DOCS.values())


# -- the OBSERVER section (format 5) ---------------------------------------------------------

M = OBSERVER_MAX_STATES


def _observer(states: int = 4, **changes: object) -> ObserverCoefficients:
    """A valid observer of ``states`` states (every used entry non-zero), then ``changes``."""
    fields: dict[str, object] = dict(
        states=states, measured=1, disturbance=states - 1, start_mask=(1 << states) - 1 & 0b11,
        bound_q31=1 << 28,
        phi_q23=tuple((i * M + j + 1) << 16 if i < states and j < states else 0
                      for i in range(M) for j in range(M)),
        gamma_prev_q23=tuple(-(i + 1) << 12 if i < states else 0 for i in range(M)),
        gamma_new_q23=tuple((i + 1) << 14 if i < states else 0 for i in range(M)),
        gain_q23=tuple((-1) ** i * (i + 1) << 20 if i < states else 0 for i in range(M)),
        rest_gain_q23=tuple((-1) ** i * (i + 1) << 14 if i < states else 0 for i in range(M)))
    fields.update(changes)
    return ObserverCoefficients(**fields)  # type: ignore[arg-type]


def _with_observer(image: ControllerImage, observer: ObserverCoefficients,
                   flag: bool = True) -> ControllerImage:
    flags = image.coefficients.flags | FeatureFlag.OBSERVER if flag else \
        image.coefficients.flags & ~FeatureFlag.OBSERVER
    return replace(image, coefficients=replace(image.coefficients, flags=flags),
                   observer=observer, _encoded=b"")


def _set(values: tuple[int, ...], index: int, value: int) -> tuple[int, ...]:
    return (*values[:index], value, *values[index + 1:])


def test_the_format_is_version_5_with_an_observer_section(fcpid_image: ControllerImage) -> None:
    assert FORMAT_VERSION == 5 and int(FeatureFlag.OBSERVER) == 0x0200
    assert FeatureFlag.OBSERVER in FeatureFlag.every()
    observer = parse_image(fcpid_image.to_bytes()).observer
    assert 2 <= observer.states <= M and observer.bound_q31 > 0  # the builder always fills it


@pytest.mark.parametrize("observer,reason", [
    (_observer(states=M + 1), f"observer states {M + 1} outside 0..{M}"),
    (_observer(states=255), "observer states 255 outside"),
    (_observer(phi_q23=_set(_observer().phi_q23, 0 * M + 4, 1)), "past its states"),
    (_observer(phi_q23=_set(_observer().phi_q23, 4 * M + 0, -1)), "past its states"),
    (_observer(phi_q23=_set(_observer().phi_q23, M * M - 1, INT32_MIN)), "past its states"),
    (_observer(gamma_prev_q23=_set(_observer().gamma_prev_q23, 4, 1)), "past its states"),
    (_observer(gamma_new_q23=_set(_observer().gamma_new_q23, 5, -1)), "past its states"),
    (_observer(gain_q23=_set(_observer().gain_q23, 4, INT32_MAX)), "past its states"),
    (_observer(rest_gain_q23=_set(_observer().rest_gain_q23, 5, -1)), "past its states"),
    (_observer(kd_share_q15=-1), "kd share must be in"),
    (_observer(kd_share_q15=(1 << 15) + 1), "kd share must be in"),
    (_observer(start_mask=1 << 4), "start_mask names states"),
    (_observer(start_mask=0x80), "start_mask names states"),
    (_observer(measured=4), "measured and disturbance"),
    (_observer(disturbance=6), "measured and disturbance"),
    (_observer(measured=2, disturbance=2), "measured and disturbance"),
    (_observer(bound_q31=-1), r"bound must be in \[0, 1\]"),
    (_observer(bound_q31=INT32_MIN), r"bound must be in \[0, 1\]"),
    (_observer(bound_q31=0), "the OBSERVER flag needs"),
    (ObserverCoefficients(), "the OBSERVER flag needs"),  # no observer at all
], ids=lambda v: v if isinstance(v, str) else "")
def test_observer_sections_the_tick_cannot_run_are_refused(fcpid_image: ControllerImage,
                                                           observer: ObserverCoefficients,
                                                           reason: str) -> None:
    """Each rule of validate_observer alone, through the wire (build, then parse)."""
    data = build_image(_with_observer(fcpid_image, observer))
    with pytest.raises(ImageValueError, match=reason) as refused:
        parse_image(data)
    assert "; " not in str(refused.value)  # the only problem found


def test_observer_rules_that_hold_only_with_the_flag(fcpid_image: ControllerImage) -> None:
    """Without OBSERVER the section is still checked for its layout, but need not hold an
    observer: no states, or a zero bound, are accepted (the builder always writes one)."""
    for observer in (ObserverCoefficients(), _observer(bound_q31=0),
                     ObserverCoefficients(measured=9, disturbance=9)):
        image = _with_observer(fcpid_image, observer, flag=False)
        assert parse_image(image.to_bytes()).observer == observer
    with pytest.raises(ImageValueError, match="past its states"):
        parse_image(build_image(_with_observer(
            fcpid_image, ObserverCoefficients(gain_q23=(1,) + (0,) * (M - 1)), flag=False)))
    with pytest.raises(ImageValueError, match="start_mask"):
        parse_image(build_image(_with_observer(
            fcpid_image, ObserverCoefficients(start_mask=1), flag=False)))
    one = _observer(states=1, measured=0, disturbance=0, start_mask=1)  # never an observer
    with pytest.raises(ImageValueError, match="measured and disturbance") as refused:
        parse_image(build_image(_with_observer(fcpid_image, one, flag=False)))
    assert "the OBSERVER flag" not in str(refused.value)
    with pytest.raises(ImageValueError, match="the OBSERVER flag needs"):
        parse_image(build_image(_with_observer(fcpid_image, one)))


def test_observer_arrays_of_the_wrong_length_are_refused(fcpid_image: ControllerImage) -> None:
    short = _observer(gain_q23=(0,) * (M - 1))
    with pytest.raises(ImageValueError, match="gain_q23 has 5 entries, not 6"):
        validate_observer(short, fcpid_image.coefficients)
    with pytest.raises(ImageValueError, match="field out of range"):
        build_image(_with_observer(fcpid_image, short))


def test_the_observer_section_has_a_fixed_size(fcpid_image: ControllerImage) -> None:
    """An OBSERVER section one entry longer, the table adding up, is a layout error."""
    data = bytearray(fcpid_image.to_bytes())
    offset = HEADER_SIZE
    while True:
        kind, length = struct.unpack_from("<HI", data, offset)
        if kind == 7:
            break
        offset += 6 + length
    struct.pack_into("<I", data, offset + 2, length + 4)
    data[offset + 6 + length:offset + 6 + length] = bytes(4)
    struct.pack_into("<I", data, 12, len(data))
    size = ObserverStruct.sizeof()
    with pytest.raises(ImageLayoutError,
                       match=f"section OBSERVER is {size + 4} bytes, expected {size}"):
        parse_image(_reseal(data))


INT32 = st.integers(INT32_MIN, INT32_MAX)


@st.composite
def observers(draw: st.DrawFn) -> ObserverCoefficients:
    """Any observer section validate_observer accepts with the OBSERVER flag."""
    n = draw(st.integers(2, M))
    measured, disturbance = draw(st.permutations(range(n)))[:2]

    def vector() -> tuple[int, ...]:
        return tuple(draw(st.lists(INT32, min_size=n, max_size=n))) + (0,) * (M - n)

    phi = [0] * (M * M)
    for i in range(n):
        for j in range(n):
            phi[i * M + j] = draw(INT32)
    return ObserverCoefficients(
        states=n, measured=measured, disturbance=disturbance,
        start_mask=draw(st.integers(0, (1 << n) - 1)), bound_q31=draw(st.integers(1, INT32_MAX)),
        phi_q23=tuple(phi), gamma_prev_q23=vector(), gamma_new_q23=vector(), gain_q23=vector(),
        rest_gain_q23=vector())


FINITE = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=150, deadline=None)
@given(observer=observers(), flag=st.booleans(),
       design=st.builds(ObserverDesign, *(FINITE,) * len(ObserverDesign.__dataclass_fields__)))
def test_an_observer_round_trips(fcpid_image: ControllerImage, observer: ObserverCoefficients,
                                 flag: bool, design: ObserverDesign) -> None:
    """Any valid observer section and any observer design record, encoded and parsed back:
    the same values, the same bytes."""
    image = replace(_with_observer(fcpid_image, observer, flag),
                    design=replace(fcpid_image.design, observer=design))
    data = image.to_bytes()
    parsed = parse_image(data)
    assert parsed == image and parsed.observer == observer
    assert parsed.design.observer == design and build_image(parsed) == data
