"""The image's scalar coefficients as the host makes and reads them: each field of
:class:`protocol.image.ControllerCoefficients` declares, in its :func:`protocol.image.wire`,
the controller parameter it encodes and the conversion between that parameter's SI value and
the raw integer (:func:`protocol.image.scalar_conversions`); here they meet the
:class:`host.params.ControllerParams` field of that name, whose :func:`host.params.setting`
gives the TOML key an error names (``pid.kp``).

:func:`host.image_builder.build_controller_image` encodes with them and ``fcpid image
inspect`` decodes with them. The per-direction friction coefficients, the flags and the
table length are built beside the tables they index (:mod:`host.image_builder`).
"""

from __future__ import annotations

from dataclasses import fields

from host.params import ControllerParams
from protocol.image import Conversion, scalar_conversions
from protocol.scaling import Scalings

COEFFICIENTS: dict[str, Conversion] = scalar_conversions()
"""Every scalar PARAMS coefficient made from one parameter, in the section's order (a test
holds each to a declared :class:`ControllerParams` field)."""


def toml_key(param: str) -> str:
    """``section.key`` of a :class:`ControllerParams` field (its :func:`host.params.setting`)."""
    f = next(f for f in fields(ControllerParams) if f.name == param)
    return f"{f.metadata['section']}.{f.metadata['key'] or f.name}"


def encode_coefficients(params: ControllerParams, scalings: Scalings) -> dict[str, int]:
    """Every coefficient of :data:`COEFFICIENTS` from ``params`` (ScalingError naming the
    TOML key of a value that does not fit)."""
    return {name: c.encode(getattr(params, c.param), scalings, toml_key(c.param))
            for name, c in COEFFICIENTS.items()}


def decode_coefficients(raw: object, scalings: Scalings) -> dict[str, float]:
    """The parameters an image's coefficients (``raw``: a ControllerCoefficients) stand for,
    by :class:`ControllerParams` field name, in SI units."""
    return {c.param: c.decode(getattr(raw, name), scalings) for name, c in COEFFICIENTS.items()}
