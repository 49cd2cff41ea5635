"""The friction model's fixed-point pieces the tick evaluates: eq 7's look-up, the static
zone of eq 2, the transition time of eq 12, and the pre-sliding state's Dahl step (beyond the
paper). Integers only; formats as :mod:`firmware_sim.controller` states them; the C port has
the same functions in ``fcpid_tick.c``."""

from __future__ import annotations

from firmware_sim.fixedpoint import clamp, interp_q15, isqrt_u64, sat16
from protocol.image import DirectionCoefficients
from protocol.scaling import GAIN_FRAC_BITS

_HALF_GAIN = 1 << (GAIN_FRAC_BITS - 1)


def stribeck_q15(
    table: tuple[int, ...], d: DirectionCoefficients, speed_q31: int
) -> int:
    """Dynamic-zone friction magnitude (eq 7) at speed magnitude ``speed_q31`` >= 0 -> Q15.

    LUT position ``(speed * lut_inv_step) >> lut_inv_shift`` is Q16 (64-bit product, truncating:
    the 16 fraction bits keep the index error below 2**-16 of a step); inside the table, linear
    interpolation; past its last point, the analytic eq 9 ``f_k + m_v*|w|`` in a 64-bit Q31
    accumulator, rounded half up to Q15 and saturated.
    """
    pos = (speed_q31 * d.lut_inv_step) >> d.lut_inv_shift
    last = len(table) - 1
    if pos >= last << 16:
        torque_q31 = (d.f_k_q15 << 16) + ((d.m_v_q23 * speed_q31 + _HALF_GAIN) >> GAIN_FRAC_BITS)
        return sat16((torque_q31 + (1 << 15)) >> 16)
    i = pos >> 16
    return interp_q15(table[i], table[i + 1], pos & 0xFFFF)


def static_zone_q15(
    sigmoid: tuple[int, ...], f_max_q15: int, ticks: int, t_yh_q16: int
) -> int | None:
    """Static-zone friction magnitude (eq 2 normalised) ``ticks`` after start-up -> Q15.

    Returns None once ``ticks > t_yh`` (the segment switch of eq 11; compared exactly as
    ``ticks << 16 > t_yh_q16``). The sigmoid LUT is ``M_sta/f_max`` over ``t/t_yh`` in [0, 1];
    its position ``ticks*(N-1)*2**32 // t_yh_q16`` is Q16 (64-bit, truncating division of
    non-negative operands). The product with ``f_max`` is Q15*Q15 rounded half up to Q15.
    """
    if ticks << 16 > t_yh_q16:
        return None
    last = len(sigmoid) - 1
    pos = ((ticks * last) << 32) // t_yh_q16
    i = pos >> 16
    s = sigmoid[last] if i >= last else interp_q15(sigmoid[i], sigmoid[i + 1], pos & 0xFFFF)
    return (f_max_q15 * s + (1 << 14)) >> 15


def transition_ticks_q16(
    u_abs_q31: int, lambda_j_q16: int, t_min_q16: int, t_max_q16: int
) -> int:
    """Transition time t_yh = lambda_J / sqrt(u_in) (eq 12) in Q16.16 ticks, clamped.

    ``u_abs_q31`` is |controller output| at start-up (Q31 of full-scale torque);
    ``lambda_j_q16`` is ``lambda_J / (T*sqrt(torque_fs))`` in Q16.16 ticks. The square root is
    exact (``isqrt(u << 31)`` is sqrt(u) in Q31); the division truncates.
    """
    if u_abs_q31 <= 0:
        return t_max_q16
    root_q31 = isqrt_u64(u_abs_q31 << 31)
    if root_q31 == 0:
        return t_max_q16
    return clamp((lambda_j_q16 << 31) // root_q31, t_min_q16, t_max_q16)


def presliding_step_q31(
    state_q31: int, dx_q31: int, bound_q31: int, k_q23: int, shape: tuple[int, ...]
) -> int:
    """One tick of the pre-sliding state (Dahl's law), returns the new state (signed Q31 of
    full-scale torque).

    ``dx_q31``: travel this tick (the estimated speed in Q31: one tick of it is the travel, in
    the integrated angle's unit); ``bound_q31`` > 0: eq 7 at that speed in the direction of
    travel (Q31 of full-scale torque); ``k_q23``: that direction's gain (Q8.23); ``shape``: h(v)
    = v**i, Q15. With s = sign(dx), the state is first clamped on the side of travel only
    (s*state <= bound): the trailing side keeps what the other direction's bound allowed, so a
    reversal between directions of unequal friction is continuous. v = min(bound - s*state,
    2*bound) / (2*bound), in [0, 1], is Q16 (``(left << 15) // bound``, non-negative operands,
    truncating): beyond -bound on the trailing side the slope is Dahl's largest, 2**i. The shape
    is interpolated at the Q16 position ``v*(N-1)``; the step ``(k * |dx| >> 23) * h >> 15``
    (both rounded half up, 64-bit products) moves the state in the direction of travel, and
    the result is clamped on that side again, so a step longer than what is left ends on the
    bound: stable at any speed.
    """
    if dx_q31 > 0:
        if state_q31 > bound_q31:
            state_q31 = bound_q31
        left = bound_q31 - state_q31
        travel = dx_q31
    else:
        if state_q31 < -bound_q31:
            state_q31 = -bound_q31
        left = bound_q31 + state_q31
        travel = -dx_q31
    if left > 2 * bound_q31:
        left = 2 * bound_q31
    v_q16 = (left << 15) // bound_q31
    last = len(shape) - 1
    pos = v_q16 * last
    i = pos >> 16
    h = shape[last] if i >= last else interp_q15(shape[i], shape[i + 1], pos & 0xFFFF)
    step = (k_q23 * travel + _HALF_GAIN) >> GAIN_FRAC_BITS
    step = (step * h + (1 << 14)) >> 15
    if dx_q31 > 0:
        state_q31 += step
        return bound_q31 if state_q31 > bound_q31 else state_q31
    state_q31 -= step
    return -bound_q31 if state_q31 < -bound_q31 else state_q31
