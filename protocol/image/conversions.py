"""What a coefficient of the parameter block means in SI units: for each scalar field of
:class:`protocol.image.ControllerCoefficients`, the controller parameter it encodes (by the
host's name for it, ``kp``) and the two directions between that SI value and the raw integer,
given the image header's :class:`~protocol.scaling.Scalings`.

A coefficient's conversion is declared in its field's :func:`protocol.image.wire`, beside its
wire format and DID; the host's image builder encodes with it and ``fcpid image inspect``
decodes with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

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
"""``encode(value_si, scalings, name) -> raw``; ScalingError naming ``name`` if it does not fit."""
Decode = Callable[[int, Scalings], float]
"""``decode(raw, scalings) -> value_si``."""


@dataclass(frozen=True)
class Conversion:
    """The SI parameter ``param`` (the host's name, e.g. ``"kp"``) a coefficient encodes,
    and its encoder and decoder (SI unit of the parameter <-> the coefficient's raw integer)."""

    param: str
    encode: Encode
    decode: Decode


def gain_q23(param: str, scale: Callable[[Scalings], float]) -> Conversion:
    """A Q8.23 gain: the SI value times ``scale(scalings)`` (normalising it, folding in T)."""
    return Conversion(param,
                      lambda v, s, key: quantize(v * scale(s), GAIN_FRAC_BITS, 32, key),
                      lambda raw, s: dequantize(raw, GAIN_FRAC_BITS) / scale(s))


def fraction_q31(param: str, to_fraction: Callable[[float, Scalings], float],
                 decode: Decode) -> Conversion:
    """A Q31 fraction in (0, 1] of the SI value, 1.0 saturating to INT32_MAX."""
    return Conversion(param,
                      lambda v, s, key: min(quantize(to_fraction(v, s), Q31_FRAC_BITS, 33, key),
                                            INT32_MAX),
                      decode)


def ticks_q16(param: str, scale: Callable[[Scalings], float]) -> Conversion:
    """A Q16.16 count of ticks: the SI value divided by ``scale(scalings)`` (seconds a tick)."""
    return Conversion(param,
                      lambda v, s, key: quantize(v / scale(s), TICK_FRAC_BITS, 32, key),
                      lambda raw, s: dequantize(raw, TICK_FRAC_BITS) * scale(s))


def speed_q31(param: str) -> Conversion:
    """A speed in rad/s as a Q31 fraction of full-scale speed."""
    return Conversion(param, lambda v, s, key: s.speed_to_q31(v, key),
                      lambda raw, s: s.speed_from_q31(raw))


def torque_q31(param: str) -> Conversion:
    """A torque in N·m as a Q31 fraction of full-scale torque."""
    return Conversion(param, lambda v, s, key: s.torque_to_q31(v, key),
                      lambda raw, s: s.torque_from_q31(raw))


def speed_gain(s: Scalings) -> float:
    """N·m/(rad/s) -> the normalised speed gain (torque fraction per speed fraction)."""
    return s.speed_gain_scale


def derivative_beta_q31(param: str) -> Conversion:
    """The derivative filter's time constant ``t_f`` (s) as its one-pole coefficient
    ``T / (t_f + T)``, Q31."""
    return fraction_q31(param, lambda t_f, s: s.period_s / (t_f + s.period_s),
                        lambda raw, s: s.period_s * ((1 << Q31_FRAC_BITS) / raw - 1.0))


def fraction_of_full_scale_q31(param: str, full_scale: Callable[[Scalings], float],
                               decode: Decode) -> Conversion:
    """A limit in SI units as a Q31 fraction of ``full_scale(scalings)``."""
    return fraction_q31(param, lambda v, s: v / full_scale(s), decode)


def one_pole_q31(param: str) -> Conversion:
    """A bandwidth in Hz as the Q31 coefficient ``1 - exp(-2 pi f T)`` of a one-pole filter."""
    return fraction_q31(
        param, lambda hz, s: 1.0 - math.exp(-2.0 * math.pi * hz * s.period_s),
        lambda raw, s: -math.log1p(-dequantize(raw, Q31_FRAC_BITS)) / (2.0 * math.pi
                                                                        * s.period_s))


def per_tick_q31(param: str) -> Conversion:
    """A rate in 1/s as its Q31 share per tick (the value times T)."""
    return Conversion(param,
                      lambda v, s, key: quantize(v * s.period_s, Q31_FRAC_BITS, 32, key),
                      lambda raw, s: dequantize(raw, Q31_FRAC_BITS) / s.period_s)
