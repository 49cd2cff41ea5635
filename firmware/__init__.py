"""The C99 port of the controller image (``include/``, ``src/``) and what builds and runs it
from Python: :mod:`firmware.build` (the ``ziglang`` compiler, cached builds),
:mod:`firmware.host` (the shared library as a drop-in engine) and :mod:`firmware.cortex_m4`
(the Cortex-M4 ELF under the ``unicorn`` emulator)."""

from __future__ import annotations

from protocol.image import (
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
)

IMAGE_STATUS: dict[int, type[ImageError]] = {
    1: ImageTruncatedError,
    2: ImageCrcError,
    3: ImageMagicError,
    4: ImageVersionError,
    5: ImageLayoutError,
    6: ImageValueError,
}
"""The C parser's status numbers (``FCPID_IMAGE_*`` of the generated header; 0: accepted) and
the refusal class each stands for: numbers of the C port's interface, written out, never the
classes' declaration order (tests/firmware/test_format_header.py pins them)."""
IMAGE_STATUS_CODES: tuple[str, ...] = ("ok", *(IMAGE_STATUS[n].code
                                                for n in range(1, len(IMAGE_STATUS) + 1)))
"""C status -> ``ImageError.code`` ("ok" for 0)."""


def refusal(status: int, where: str) -> ImageError:
    """The ImageError for a C parser status (``where`` says which parser refused)."""
    cls = IMAGE_STATUS.get(status)
    if cls is None:
        return ImageError(f"{where} returned the unknown status {status}")
    return cls(f"{where} refused an image Python accepted ({cls.code})")


OBSERVER_STATE_FIELDS: tuple[str, ...] = tuple(f"obs_x{i}" for i in range(OBSERVER_MAX_STATES))
"""The C struct's observer states, one field each in its field table (``fcpid_host.c``)."""


def observer_state_names(image: ControllerImage) -> tuple[str, ...]:
    """The observer states ``FcpidController.state()`` lists after its STATE_FIELDS for
    ``image``: ``obs_x0`` .. as many as the observer has with the OBSERVER flag, else none."""
    on = image.coefficients.flags & FeatureFlag.OBSERVER
    return OBSERVER_STATE_FIELDS[:image.observer.states] if on else ()
