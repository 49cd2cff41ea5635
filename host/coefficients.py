"""How each scalar coefficient of the image's PARAMS section is made from a parameter, and
read back: one :class:`Coefficient` per field of
:class:`protocol.image.ControllerCoefficients`, naming the :class:`host.params.ControllerParams`
field it comes from and its two directions between SI units and the fixed-point integer.

:func:`host.image_builder.build_controller_image` encodes with it, ``fcpid image inspect``
decodes with it, and an error names the parameter's TOML key (``pid.kp``) from the field's
own declaration. The per-direction friction coefficients, the flags and the table length
are built beside the tables they index (:mod:`host.image_builder`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

from host.params import ControllerParams
from protocol.scaling import (
    GAIN_FRAC_BITS,
    INT32_MAX,
    Q31_FRAC_BITS,
    TICK_FRAC_BITS,
    Scalings,
    dequantize,
    quantize,
)

Encode = Callable[[float, Scalings, str], int]
Decode = Callable[[int, Scalings], float]


@dataclass(frozen=True)
class Coefficient:
    """A PARAMS coefficient: the parameter it is made from (a :class:`ControllerParams`
    field), ``encode(value, scalings, toml_key) -> raw`` (ScalingError naming the key when
    the value does not fit) and ``decode(raw, scalings) -> value``, the value in the
    parameter's SI unit."""

    param: str
    encode: Encode
    decode: Decode


def _gain(scale: Callable[[Scalings], float]) -> tuple[Encode, Decode]:
    """A Q8.23 gain: the SI value times ``scale`` (normalising it, folding in T)."""
    return (lambda v, s, key: quantize(v * scale(s), GAIN_FRAC_BITS, 32, key),
            lambda raw, s: dequantize(raw, GAIN_FRAC_BITS) / scale(s))


def _fraction_q31(to_fraction: Callable[[float, Scalings], float]) -> Encode:
    """A Q31 fraction in (0, 1] from the SI value, 1.0 saturating to INT32_MAX."""
    return lambda v, s, key: min(quantize(to_fraction(v, s), Q31_FRAC_BITS, 33, key),
                                 INT32_MAX)


def _ticks_q16(scale: Callable[[Scalings], float]) -> tuple[Encode, Decode]:
    """A Q16.16 count of ticks: the SI value divided by ``scale``."""
    return (lambda v, s, key: quantize(v / scale(s), TICK_FRAC_BITS, 32, key),
            lambda raw, s: dequantize(raw, TICK_FRAC_BITS) * scale(s))


def _speed() -> tuple[Encode, Decode]:
    return (lambda v, s, key: s.speed_to_q31(v, key), lambda raw, s: s.speed_from_q31(raw))


def _torque() -> tuple[Encode, Decode]:
    return (lambda v, s, key: s.torque_to_q31(v, key), lambda raw, s: s.torque_from_q31(raw))


def _g(s: Scalings) -> float:
    return s.speed_gain_scale



COEFFICIENTS: dict[str, Coefficient] = {
    "kp_q23": Coefficient("kp", *_gain(_g)),
    "ki_t_q23": Coefficient("ki", *_gain(lambda s: s.period_s * _g(s))),
    "kd_t_q23": Coefficient("kd", *_gain(lambda s: _g(s) / s.period_s)),
    "deriv_beta_q31": Coefficient(
        "t_f", _fraction_q31(lambda t_f, s: s.period_s / (t_f + s.period_s)),
        lambda raw, s: s.period_s * ((1 << Q31_FRAC_BITS) / raw - 1.0)),
    "lambda1_q31": Coefficient("lambda1", *_speed()),
    "lambda2_q31": Coefficient("lambda2", *_speed()),
    "tau_g_t_q23": Coefficient("tau_g", *_gain(lambda s: _g(s) / s.period_s)),
    "a_g_q31": Coefficient("a_g", *_torque()),
    "omega_g_q31": Coefficient("omega_g", *_speed()),
    "kpos_t_q31": Coefficient(
        "kpos", lambda v, s, key: quantize(v * s.period_s, Q31_FRAC_BITS, 32, key),
        lambda raw, s: dequantize(raw, Q31_FRAC_BITS) / s.period_s),
    "speed_limit_q31": Coefficient(
        "speed_limit_rad_s", _fraction_q31(lambda v, s: v / s.speed_fs_rad_s),
        lambda raw, s: s.speed_from_q31(raw)),
    "torque_limit_q31": Coefficient(
        "torque_limit_nm", _fraction_q31(lambda v, s: v / s.torque_fs_nm),
        lambda raw, s: s.torque_from_q31(raw)),
    "gq_beta_q31": Coefficient(
        "loop_bandwidth_hz",
        _fraction_q31(lambda hz, s: 1.0 - math.exp(-2.0 * math.pi * hz * s.period_s)),
        lambda raw, s: -math.log1p(-dequantize(raw, Q31_FRAC_BITS)) / (2.0 * math.pi
                                                                        * s.period_s)),
    "lambda_j_q16": Coefficient("lambda_j", *_ticks_q16(
        lambda s: s.period_s * math.sqrt(s.torque_fs_nm))),
    "t_yh_min_q16": Coefficient("t_yh_min_s", *_ticks_q16(lambda s: s.period_s)),
    "t_yh_max_q16": Coefficient("t_yh_max_s", *_ticks_q16(lambda s: s.period_s)),
}
"""Every scalar PARAMS coefficient but ``flags`` and ``lut_points``, in the section's order
(a test holds it to the dataclass and to :data:`protocol.uds.PARAMETER_DIDS`)."""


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
