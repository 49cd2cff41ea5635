"""The C99 port of the controller image (``include/``, ``src/``) and what builds and runs it
from Python: :mod:`firmware.build` (the ``ziglang`` compiler, cached builds),
:mod:`firmware.host` (the shared library as a drop-in engine) and :mod:`firmware.cortex_m4`
(the Cortex-M4 ELF under the ``unicorn`` emulator)."""

from __future__ import annotations

from protocol.image import OBSERVER_MAX_STATES, ControllerImage, FeatureFlag, ImageError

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


OBSERVER_STATE_FIELDS: tuple[str, ...] = tuple(f"obs_x{i}" for i in range(OBSERVER_MAX_STATES))
"""The C struct's observer states, one field each in its field table (``fcpid_host.c``)."""


def observer_state_names(image: ControllerImage) -> tuple[str, ...]:
    """The observer states ``FcpidController.state()`` lists after its STATE_FIELDS for
    ``image``: ``obs_x0`` .. as many as the observer has with the OBSERVER flag, else none."""
    on = image.coefficients.flags & FeatureFlag.OBSERVER
    return OBSERVER_STATE_FIELDS[:image.observer.states] if on else ()
