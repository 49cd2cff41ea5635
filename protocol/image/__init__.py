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

The package's modules: :mod:`~protocol.image.layout` (constants, structs, the parameter
block's fields, each with its wire format, DID and SI meaning),
:mod:`~protocol.image.conversions` (the SI conversions those fields declare),
:mod:`~protocol.image.codec` (build and parse), :mod:`~protocol.image.features`,
:mod:`~protocol.image.errors`, :mod:`~protocol.image.trailer`; every name is importable from
``protocol.image``.
"""

from protocol.image.codec import (
    ControllerImage,
    build_image,
    image_crc32,
    image_trailer,
    parse_header,
    parse_image,
    split_image,
    validate_coefficients,
    validate_observer,
)
from protocol.image.conversions import Conversion
from protocol.image.errors import (
    ImageCrcError,
    ImageError,
    ImageLayoutError,
    ImageMagicError,
    ImageTruncatedError,
    ImageValueError,
    ImageVersionError,
)
from protocol.image.features import (
    FEATURE_DOCS,
    FEATURE_PRESETS,
    FeatureFlag,
)
from protocol.image.layout import (
    CRC_SIZE,
    DIRECTIONS,
    FORMAT_VERSION,
    HEADER_SIZE,
    IMAGE_MAGIC,
    KD_SHARE_ONE_Q15,
    MAX_LUT_POINTS,
    MAX_SECURITY_COUNTER,
    NON_NEGATIVE,
    OBSERVER_MAX_STATES,
    SECTION_HEADER_SIZE,
    ControllerCoefficients,
    DesignRecord,
    DesignStruct,
    DirectionCoefficients,
    DirectionStruct,
    FrictionDesignStruct,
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
    parameter_dids,
    scalar_conversions,
    struct_of,
    wire,
)
from protocol.image.trailer import (
    TLV_HEADER_SIZE,
    TLV_LENGTHS,
    TRAILER_INFO_SIZE,
    TRAILER_MAGIC,
    ImageTrailer,
    TlvType,
    build_trailer,
    parse_trailer,
)

__all__ = [
    "CRC_SIZE",
    "DIRECTIONS",
    "FEATURE_DOCS",
    "FEATURE_PRESETS",
    "FORMAT_VERSION",
    "HEADER_SIZE",
    "IMAGE_MAGIC",
    "KD_SHARE_ONE_Q15",
    "MAX_LUT_POINTS",
    "MAX_SECURITY_COUNTER",
    "NON_NEGATIVE",
    "OBSERVER_MAX_STATES",
    "SECTION_HEADER_SIZE",
    "TLV_HEADER_SIZE",
    "TLV_LENGTHS",
    "TRAILER_INFO_SIZE",
    "TRAILER_MAGIC",
    "ControllerCoefficients",
    "ControllerImage",
    "Conversion",
    "DesignRecord",
    "DesignStruct",
    "DirectionCoefficients",
    "DirectionStruct",
    "FeatureFlag",
    "FrictionDesignStruct",
    "FrictionParams",
    "HeaderStruct",
    "ImageCrcError",
    "ImageError",
    "ImageHeader",
    "ImageLayoutError",
    "ImageMagicError",
    "ImageTrailer",
    "ImageTruncatedError",
    "ImageValueError",
    "ImageVersionError",
    "ObserverCoefficients",
    "ObserverDesign",
    "ObserverStruct",
    "ParamsStruct",
    "SectionHeaderStruct",
    "SectionKind",
    "TlvType",
    "build_image",
    "build_trailer",
    "image_crc32",
    "image_trailer",
    "non_negative_coefficients",
    "parameter_dids",
    "parse_header",
    "parse_image",
    "parse_trailer",
    "scalar_conversions",
    "split_image",
    "struct_of",
    "validate_coefficients",
    "validate_observer",
    "wire",
]
