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
    HEADER_SIZE,
    ControllerImage,
    ImageCrcError,
    ImageError,
    ImageLayoutError,
    ImageMagicError,
    ImageTruncatedError,
    ImageValueError,
    ImageVersionError,
    build_image,
    image_crc32,
    parse_image,
)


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
    for version in (1, 2, 4):  # 1: no security counter or trailer; 2: no pre-sliding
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
