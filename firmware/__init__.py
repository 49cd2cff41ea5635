"""The C99 port of the controller image (``include/``, ``src/``) and what builds and runs it
from Python: :mod:`firmware.build` (the ``ziglang`` compiler, cached builds),
:mod:`firmware.host` (the shared library as a drop-in engine) and :mod:`firmware.cortex_m4`
(the Cortex-M4 ELF under the ``unicorn`` emulator)."""

from __future__ import annotations

from protocol.image import ImageError

IMAGE_REFUSALS: tuple[type[ImageError], ...] = tuple(ImageError.__subclasses__())
"""The refusal classes in the order protocol/image.py declares them: the C parser's status n
(n >= 1, ``FCPID_IMAGE_*`` of the generated header) is ``IMAGE_REFUSALS[n - 1]``."""
IMAGE_STATUS_CODES: tuple[str, ...] = ("ok", *(cls.code for cls in IMAGE_REFUSALS))
"""C status -> ``ImageError.code`` ("ok" for 0)."""


def refusal(status: int, where: str) -> ImageError:
    """The ImageError for a C parser status (``where`` says which parser refused)."""
    if not 1 <= status <= len(IMAGE_REFUSALS):
        return ImageError(f"{where} returned the unknown status {status}")
    cls = IMAGE_REFUSALS[status - 1]
    return cls(f"{where} refused an image Python accepted ({cls.code})")
