"""Random valid images and random tick inputs, from a random.Random (hypothesis supplies one
with ``st.randoms()``; the sanitizer corpus uses a seeded one).

Coefficients range over everything ``validate_coefficients`` admits, extremes included, so the
64-bit intermediates and every saturation of the tick are reached; inputs hold a mode and a
reference for a while (the static zone and the filters need a history), then jump.
"""

from __future__ import annotations

import random
from dataclasses import replace

from protocol.image import ControllerImage, DirectionCoefficients, FeatureFlag, parse_image
from protocol.modes import ControlMode
from protocol.scaling import INT32_MAX, INT32_MIN, INT64_MAX, INT64_MIN

TickArgs = tuple[int, int, int, int, int]
"""(gyro_q31, mode, ref, pos_ref, base_rate_q31)."""


def _nonneg(rng: random.Random, typical: int, hi: int = INT32_MAX) -> int:
    return rng.choice((0, 1, hi, rng.randrange(hi + 1), min(hi, max(0, typical)),
                       min(hi, max(0, typical * 4)), min(hi, max(0, typical // 4))))


def _positive(rng: random.Random, typical: int, hi: int = INT32_MAX) -> int:
    return max(1, _nonneg(rng, typical, hi))


def _direction(rng: random.Random, d: DirectionCoefficients) -> DirectionCoefficients:
    f_max = _nonneg(rng, d.f_max_q15, 32767)
    return DirectionCoefficients(
        f_max_q15=f_max, f_k_q15=rng.randint(0, f_max), m_v_q23=_nonneg(rng, d.m_v_q23),
        lut_inv_step=_positive(rng, d.lut_inv_step),
        lut_inv_shift=rng.choice((0, 62, rng.randint(0, 62), d.lut_inv_shift)),
        presliding_k_q23=_nonneg(rng, d.presliding_k_q23))


def random_image(rng: random.Random, base: ControllerImage,
                 flags_set: int = 0) -> ControllerImage:
    """A valid image with random coefficients and tables (``base`` gives typical values);
    random feature flags, with those of ``flags_set`` always on."""
    c = base.coefficients
    n = rng.choice((2, 3, 17, c.lut_points))
    lambda2 = _positive(rng, c.lambda2_q31)
    t_min = rng.choice((1 << 16, _positive(rng, c.t_yh_min_q16) | (1 << 16)))
    coefficients = replace(
        c, flags=rng.randrange(int(FeatureFlag.every()) + 1) | flags_set, lut_points=n,
        kp_q23=_nonneg(rng, c.kp_q23), ki_t_q23=_nonneg(rng, c.ki_t_q23),
        kd_t_q23=_nonneg(rng, c.kd_t_q23), deriv_beta_q31=_positive(rng, c.deriv_beta_q31),
        lambda1_q31=rng.randrange(lambda2), lambda2_q31=lambda2,
        tau_g_t_q23=_nonneg(rng, c.tau_g_t_q23), a_g_q31=_nonneg(rng, c.a_g_q31),
        omega_g_q31=_nonneg(rng, c.omega_g_q31), kpos_t_q31=_nonneg(rng, c.kpos_t_q31),
        speed_limit_q31=_positive(rng, c.speed_limit_q31),
        torque_limit_q31=_positive(rng, c.torque_limit_q31),
        gq_beta_q31=_positive(rng, c.gq_beta_q31), lambda_j_q16=_nonneg(rng, c.lambda_j_q16),
        t_yh_min_q16=t_min, t_yh_max_q16=rng.choice((t_min, rng.randint(t_min, INT32_MAX))),
        cw=_direction(rng, c.cw), ccw=_direction(rng, c.ccw))

    def table() -> tuple[int, ...]:
        return tuple(rng.randint(0, 32767) for _ in range(n))

    image = replace(base, coefficients=coefficients, stribeck_cw=table(), stribeck_ccw=table(),
                    sigmoid=tuple(sorted(table())), presliding_shape=tuple(sorted(table())),
                    _encoded=b"")
    return parse_image(image.to_bytes())


def extreme_presliding_image(base: ControllerImage, flags: int) -> ControllerImage:
    """PRESLIDING at the ends of its domain: the largest gain, eq 7 at full scale in both
    directions (the largest bound), a shape of ones, no speed limit and an estimate that
    follows the reference at once: every tick's step is as large as the format allows."""
    c = base.coefficients
    n = c.lut_points
    full = DirectionCoefficients(f_max_q15=32767, f_k_q15=32767, m_v_q23=INT32_MAX,
                                 lut_inv_step=INT32_MAX, lut_inv_shift=0,
                                 presliding_k_q23=INT32_MAX)
    coefficients = replace(c, flags=flags, speed_limit_q31=INT32_MAX,
                           torque_limit_q31=INT32_MAX, gq_beta_q31=INT32_MAX, cw=full,
                           ccw=replace(full, presliding_k_q23=INT32_MAX // 3))
    image = replace(base, coefficients=coefficients, stribeck_cw=(32767,) * n,
                    stribeck_ccw=(32767,) * n, presliding_shape=(32767,) * n, _encoded=b"")
    return parse_image(image.to_bytes())


def _int32(rng: random.Random, typical: int) -> int:
    return rng.choice((INT32_MAX, INT32_MIN, 0, 1, -1, rng.randint(INT32_MIN, INT32_MAX),
                       typical, -typical, typical + rng.randint(-1000, 1000)))


def random_inputs(rng: random.Random, image: ControllerImage, ticks: int) -> list[TickArgs]:
    """Segments of a held mode and reference, with a noisy gyro that roughly follows it."""
    slim = image.coefficients.speed_limit_q31
    out: list[TickArgs] = []
    modes = [int(ControlMode.SPEED)] * 5 + [int(ControlMode.POSITION)] * 3 + [
        int(ControlMode.TORQUE), int(ControlMode.DISABLED)]
    while len(out) < ticks:
        mode = rng.choice(modes) if rng.random() > 0.03 else rng.randint(INT32_MIN, INT32_MAX)
        ref = _int32(rng, rng.randint(-slim // 8, slim // 8))
        pos_ref = rng.choice((0, INT64_MAX, INT64_MIN, rng.randint(INT64_MIN, INT64_MAX),
                              rng.randint(-(1 << 40), 1 << 40)))
        base_rate = rng.choice((0, 0, 0, _int32(rng, slim // 100)))
        for _ in range(rng.randint(1, 60)):
            follow = max(INT32_MIN, min(INT32_MAX, ref * rng.randint(0, 12) // 10))
            gyro = rng.choice((follow + rng.randint(-5000, 5000), _int32(rng, follow)))
            gyro = max(INT32_MIN, min(INT32_MAX, gyro))
            out.append((gyro, mode, ref, pos_ref, base_rate))
    return out[:ticks]
