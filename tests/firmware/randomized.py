"""Random valid images and random tick inputs, from a random.Random (hypothesis supplies one
with ``st.randoms()``; the sanitizer corpus uses a seeded one).

Coefficients range over everything ``validate_coefficients`` admits, extremes included, so the
64-bit intermediates and every saturation of the tick are reached; inputs hold a mode and a
reference for a while (the static zone and the filters need a history), then jump.
"""

from __future__ import annotations

import random
from dataclasses import replace

from protocol.image import (
    OBSERVER_MAX_STATES,
    ControllerImage,
    DirectionCoefficients,
    FeatureFlag,
    ObserverCoefficients,
    parse_image,
)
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


def _coefficient(rng: random.Random, typical: int) -> int:
    return rng.choice((0, 1, -1, INT32_MAX, INT32_MIN, typical, -typical,
                       typical >> rng.randint(1, 12), rng.randint(INT32_MIN, INT32_MAX)))


def random_observer(rng: random.Random, base: ObserverCoefficients) -> ObserverCoefficients:
    """A valid observer section: 2..OBSERVER_MAX_STATES states, any measured, disturbance and
    start states, any positive bound, any share of the derivative. Half the time its model
    and gain are ``base``'s (a designed, stable observer, zero-padded to the new size) with a
    few entries changed, else every entry is drawn from the int32 extremes and random values
    (saturation everywhere)."""
    m = OBSERVER_MAX_STATES
    n = rng.choice((2, 3, m, rng.randint(2, m), max(2, base.states)))
    designed = rng.random() < 0.5

    def entry(typical: int) -> int:
        return typical if designed and rng.random() < 0.9 else _coefficient(rng, typical)

    def vector(values: tuple[int, ...]) -> tuple[int, ...]:
        return tuple(entry(values[i]) for i in range(n)) + (0,) * (m - n)

    phi = [0] * (m * m)
    for i in range(n):
        for j in range(n):
            phi[i * m + j] = entry(base.phi_q23[i * m + j])
    measured, disturbance = rng.sample(range(n), 2)
    if designed and base.states <= n and rng.random() < 0.7:
        measured, disturbance = base.measured, base.disturbance
    return ObserverCoefficients(
        states=n, measured=measured, disturbance=disturbance,
        start_mask=rng.choice((0, (1 << n) - 1, base.start_mask & ((1 << n) - 1),
                               rng.randrange(1 << n))),
        bound_q31=rng.choice((1, INT32_MAX, base.bound_q31 or 1, rng.randint(1, INT32_MAX))),
        kd_share_q15=rng.choice((0, 1 << 15, base.kd_share_q15, rng.randint(0, 1 << 15))),
        phi_q23=tuple(phi), gamma_prev_q23=vector(base.gamma_prev_q23),
        gamma_new_q23=vector(base.gamma_new_q23), gain_q23=vector(base.gain_q23),
        rest_gain_q23=vector(base.rest_gain_q23))


def extreme_observer(n: int = OBSERVER_MAX_STATES) -> ObserverCoefficients:
    """The observer at the ends of its domain: every coefficient of the model and the gain
    INT32_MIN or INT32_MAX (alternating, so products of both signs reach 2**62 and the model
    input's 65535 * 2**47), the largest bound, every state started from the gyro."""
    m = OBSERVER_MAX_STATES

    def extreme(k: int) -> int:
        return INT32_MIN if k % 2 else INT32_MAX

    phi = [0] * (m * m)
    for i in range(n):
        for j in range(n):
            phi[i * m + j] = extreme(i + j)
    pad = (0,) * (m - n)
    return ObserverCoefficients(
        states=n, measured=n - 1, disturbance=0, start_mask=(1 << n) - 1, bound_q31=INT32_MAX,
        phi_q23=tuple(phi), gamma_prev_q23=tuple(extreme(i) for i in range(n)) + pad,
        gamma_new_q23=tuple(extreme(i + 1) for i in range(n)) + pad,
        gain_q23=tuple(extreme(i) for i in range(n)) + pad,
        rest_gain_q23=tuple(extreme(i + 2) for i in range(n)) + pad)


def random_image(rng: random.Random, base: ControllerImage,
                 flags_set: int = 0) -> ControllerImage:
    """A valid image with random coefficients and tables (``base`` gives typical values);
    random feature flags, with those of ``flags_set`` always on, and a random observer
    section (:func:`random_observer`), which runs when the OBSERVER flag is on."""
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
                    observer=random_observer(rng, base.observer), _encoded=b"")
    return parse_image(image.to_bytes())


def extreme_presliding_image(base: ControllerImage, flags: int,
                             observer: ObserverCoefficients | None = None) -> ControllerImage:
    """PRESLIDING at the ends of its domain: the largest gain, eq 7 at full scale in both
    directions (the largest bound), a shape of ones, no speed limit and an estimate that
    follows the reference at once: every tick's step is as large as the format allows. With
    ``observer`` (and the OBSERVER flag in ``flags``) the feed-forward of ±32767 meets a
    command of the other sign: the observer's model input reaches ±65535 in Q15."""
    c = base.coefficients
    n = c.lut_points
    full = DirectionCoefficients(f_max_q15=32767, f_k_q15=32767, m_v_q23=INT32_MAX,
                                 lut_inv_step=INT32_MAX, lut_inv_shift=0,
                                 presliding_k_q23=INT32_MAX)
    coefficients = replace(c, flags=flags, speed_limit_q31=INT32_MAX,
                           torque_limit_q31=INT32_MAX, gq_beta_q31=INT32_MAX, cw=full,
                           ccw=replace(full, presliding_k_q23=INT32_MAX // 3))
    image = replace(base, coefficients=coefficients, stribeck_cw=(32767,) * n,
                    stribeck_ccw=(32767,) * n, presliding_shape=(32767,) * n,
                    observer=observer or base.observer, _encoded=b"")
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
