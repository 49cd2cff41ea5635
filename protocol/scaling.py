"""Number formats and physical scalings shared by the drive and the host.

This module is the single home of every Q format used on the wire and in the controller image,
and of the conversion between physical units and those integers. It is pure: no I/O, no state.

Conventions (CMSIS-DSP style):

* ``Qm.n`` is a signed two's-complement integer whose real value is ``raw / 2**n``.
* Speeds are Q31 fractions of the image's full-scale speed ``speed_fs`` (rad/s).
* Torques are Q15 (command, LUT entries) or Q31 (internal terms) fractions of the image's
  full-scale torque ``torque_fs`` (N·m), the drive's peak torque.
* Gains that may exceed 1 after normalisation are Q8.23 in int32 (range ±256).
* Times in ticks that need a fraction are Q16.16 in int32.
* The integrated angle is an int64 count of ``speed_fs * period / 2**31`` radians: each tick
  adds the measured speed's Q31 raw value, so integration is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

INT16_MIN = -(1 << 15)
INT16_MAX = (1 << 15) - 1
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1

Q15_FRAC_BITS = 15
"""Torque command and LUT entries: Q15 fraction of full-scale torque."""
Q31_FRAC_BITS = 31
"""Speeds, internal torque terms, filter coefficients: Q31."""
GAIN_FRAC_BITS = 23
"""Normalised gains: Q8.23 in int32."""
TICK_FRAC_BITS = 16
"""Durations in ticks with a fraction: Q16.16 in int32."""
INTEGRATOR_FRAC_BITS = 47
"""Integrator state: Q16.47 in int64 (16 guard bits below Q31 so rounding does not accumulate)."""
ALPHA_ONE = 1 << 15
"""Variable-integral coefficient alpha_i (eq 14) is unsigned Q15 with 1.0 represented exactly."""
POSITION_ERROR_SHIFT = 8
"""Position error is narrowed by this right shift (round half up) before the int32 gain product."""

LUT_POINTS_DEFAULT = 129
"""Entries per look-up table (128 intervals): interpolation error of eq 7 stays far below 1 LSB."""
STRIBECK_LUT_SPAN = 4.0
"""Stribeck LUTs cover 0..4·omega_s; beyond, exp(-(w/ws)^2) < 1.2e-7 and eq 9 is exact enough."""


class ScalingError(ValueError):
    """A physical value cannot be represented in the requested fixed-point format."""


def quantize(value: float, frac_bits: int, total_bits: int, name: str = "value") -> int:
    """Round ``value`` to the nearest ``Q(total_bits-1-frac_bits).frac_bits`` integer.

    Ties round up (towards +inf), the convention used everywhere in this project.
    Raises :class:`ScalingError` naming ``name`` when the result does not fit ``total_bits``.
    """
    if not math.isfinite(value):
        raise ScalingError(f"{name}: {value!r} is not a finite number")
    raw = math.floor(value * (1 << frac_bits) + 0.5)
    lo, hi = -(1 << (total_bits - 1)), (1 << (total_bits - 1)) - 1
    if not lo <= raw <= hi:
        limit = hi / (1 << frac_bits)
        raise ScalingError(
            f"{name}: {value!r} is out of range for Q{total_bits - 1 - frac_bits}.{frac_bits} "
            f"(|x| <= {limit:.6g})"
        )
    return raw


def dequantize(raw: int, frac_bits: int) -> float:
    """Real value of a fixed-point integer with ``frac_bits`` fractional bits."""
    return raw / (1 << frac_bits)


@dataclass(frozen=True)
class Scalings:
    """Physical meaning of the controller's integers; carried in the image header.

    ``speed_fs_rad_s``: speed whose Q31 raw value is 2**31 (rad/s).
    ``torque_fs_nm``: torque whose Q15 raw value is 2**15 (N·m); the drive's peak torque.
    ``period_s``: control period T (s).
    """

    speed_fs_rad_s: float
    torque_fs_nm: float
    period_s: float

    def speed_to_q31(self, speed_rad_s: float, name: str = "speed") -> int:
        """Speed in rad/s -> Q31 fraction of full scale (round half up, range checked)."""
        return quantize(speed_rad_s / self.speed_fs_rad_s, Q31_FRAC_BITS, 32, name)

    def speed_from_q31(self, raw: int) -> float:
        """Q31 speed -> rad/s."""
        return raw * self.speed_fs_rad_s / (1 << Q31_FRAC_BITS)

    def torque_to_q15(self, torque_nm: float, name: str = "torque") -> int:
        """Torque in N·m -> Q15 fraction of full scale."""
        return quantize(torque_nm / self.torque_fs_nm, Q15_FRAC_BITS, 16, name)

    def torque_to_q31(self, torque_nm: float, name: str = "torque") -> int:
        """Torque in N·m -> Q31 fraction of full scale."""
        return quantize(torque_nm / self.torque_fs_nm, Q31_FRAC_BITS, 32, name)

    def torque_from_q15(self, raw: int) -> float:
        """Q15 torque -> N·m."""
        return raw * self.torque_fs_nm / (1 << Q15_FRAC_BITS)

    def torque_from_q31(self, raw: int) -> float:
        """Q31 torque -> N·m."""
        return raw * self.torque_fs_nm / (1 << Q31_FRAC_BITS)

    def ticks(self, seconds: float) -> int:
        """Control periods in ``seconds``, rounded to the nearest, at least one."""
        return max(1, round(seconds / self.period_s))

    @property
    def angle_lsb_rad(self) -> float:
        """Radians per unit of the int64 integrated angle (speed LSB times one period)."""
        return self.speed_fs_rad_s * self.period_s / (1 << Q31_FRAC_BITS)

    def angle_to_units(self, angle_rad: float) -> int:
        """Angle in rad -> int64 integrated-angle units (round half up)."""
        return math.floor(angle_rad / self.angle_lsb_rad + 0.5)

    def angle_from_units(self, units: int) -> float:
        """int64 integrated-angle units -> rad."""
        return units * self.angle_lsb_rad

    @property
    def speed_gain_scale(self) -> float:
        """Multiply a gain in N·m/(rad/s) by this to get the normalised (dimensionless) gain."""
        return self.speed_fs_rad_s / self.torque_fs_nm
