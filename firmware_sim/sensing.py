"""Drive-side sensor processing: the base's inertial rate from the gyro and the encoder.

The gyro measures the payload's inertial rate w; the encoder the shaft angle relative to the
base, whose per-tick difference is the relative rate w - w_b. Their difference is the base rate
w_b (Q31 of full-scale speed), the input FCPID's feed-forward needs when the base moves
(docs/architecture.md §5; the paper's Exp. 3): friction acts on the relative speed
``r - w_b``, not on ``r``.
Integers only in :meth:`BaseRateEstimator.update`; the count-to-speed multiplier is computed
once at configuration time.
"""

from __future__ import annotations

import math

from firmware_sim.fixedpoint import sat32
from protocol.image import ControllerImage, FeatureFlag, ImageHeader

ENCODER_WRAP = 1 << 16
"""The sensor frame carries the low 16 bits of the encoder count."""
RATE_SHIFT = 24
"""Fraction bits of the count-to-speed multiplier (Q24)."""


def counts_to_speed_q24(counts_per_rev: int, header: ImageHeader) -> int:
    """Q31 speed of one encoder count per control period, as a Q24 multiplier.

    One count per tick is ``2*pi/counts_per_rev / T`` rad/s; divided by the full-scale speed
    and scaled by 2**31 that is its Q31 value. Computed once (floating point at configuration,
    like a drive's init code), rounded to the nearest Q24 integer.
    """
    if counts_per_rev <= 0:
        raise ValueError(f"encoder counts per revolution must be positive, got {counts_per_rev}")
    speed_per_count = math.tau / counts_per_rev / (header.period_ns * 1e-9)
    return round(speed_per_count / (header.speed_fs_urad_s * 1e-6) * (1 << (31 + RATE_SHIFT)))


FILTER_SHIFT = 2
"""First-order low-pass on the raw estimate, y += (x - y) >> 2: a 4-tick time constant
(4 ms at 1 kHz, 1.4° of phase at the 1 Hz base motion)."""
DEADBAND_COUNTS_PER_TICK = 1.5
"""Below this many encoder counts per period the estimate is quantisation, not motion: a
20-bit encoder resolves 6e-3 rad/s per count and tick, more than the 3.5e-3 rad/s of Exp. 1's
whole square wave. Inside the band the base counts as still (estimate 0)."""


class BaseRateEstimator:
    """w_b = gyro - (encoder difference per tick), both Q31 of full-scale speed, low-passed
    (:data:`FILTER_SHIFT`) and with a deadband (:data:`DEADBAND_COUNTS_PER_TICK`). With
    ``low_pass`` off (for images with BASE_DIRECT) the one-period estimate goes through the
    deadband alone: half a period of lag instead of four. Its quantisation, ±half a count per
    tick, then reaches the feed-forward only outside the deadband, where it is a few per cent
    of the speed and never reverses its sign.

    The first update after :meth:`reset` has no previous count and returns 0 (still base
    assumed), so a restart never sees a jump from an earlier encoder position.
    """

    __slots__ = ("_deadband_q31", "_k_q24", "filtered_q31", "last_count", "low_pass")

    def __init__(self, counts_per_rev: int, header: ImageHeader, low_pass: bool = True
                 ) -> None:
        self._k_q24 = counts_to_speed_q24(counts_per_rev, header)
        self._deadband_q31 = round(DEADBAND_COUNTS_PER_TICK * self._k_q24 / (1 << RATE_SHIFT))
        self.low_pass = low_pass
        self.reset()

    @classmethod
    def for_image(cls, counts_per_rev: int, image: ControllerImage) -> BaseRateEstimator:
        """The estimator an image's flags ask for (BASE_DIRECT: no low-pass)."""
        return cls(counts_per_rev, image.header,
                   low_pass=not image.coefficients.flags & FeatureFlag.BASE_DIRECT)

    def reset(self) -> None:
        self.last_count: int | None = None
        self.filtered_q31 = 0

    def update(self, gyro_q31: int, encoder_low16: int) -> int:
        """Base rate this tick (Q31) from the gyro (Q31) and the encoder's low 16 bits."""
        last, self.last_count = self.last_count, encoder_low16
        if last is None:
            return 0
        delta = ((encoder_low16 - last + (ENCODER_WRAP >> 1)) & (ENCODER_WRAP - 1)) \
            - (ENCODER_WRAP >> 1)
        relative = (delta * self._k_q24 + (1 << (RATE_SHIFT - 1))) >> RATE_SHIFT
        raw = sat32(gyro_q31 - relative)
        if self.low_pass:
            y = self.filtered_q31
            y += (raw - y + (1 << (FILTER_SHIFT - 1))) >> FILTER_SHIFT
        else:
            y = raw
        self.filtered_q31 = y
        band = self._deadband_q31
        return 0 if -band <= y <= band else y
