"""Why an image is refused: one class per failure, each with a stable ``code``."""

from __future__ import annotations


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
