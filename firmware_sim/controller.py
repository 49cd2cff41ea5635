"""The FCPID controller image's tick: integers only, bit-exact, one call per control period.

The state after N ticks is a pure function of the image and the N input tuples
``(gyro_q31, mode, ref, pos_ref, base_rate_q31)`` (the contract: docs/architecture.md §5).
Paper equations are cited where they are implemented; the paper's errata
(docs/architecture.md §10) are noted where the code departs from the printed text.

Formats (see ``protocol.scaling``): speeds Q31 of full-scale speed, torque terms Q31 of
full-scale torque, command and LUTs Q15, gains Q8.23, integrator Q16.47 in int64, integrated
angle int64 in units of one speed LSB times one period. All right shifts round half up except
the LUT position computations, which truncate (documented at each). The hot path below inlines
the primitives of :mod:`firmware_sim.fixedpoint` by hand for speed; the conformance vectors and
``tests/firmware_sim/test_controller.py`` pin the inlined code to those definitions.
"""

from __future__ import annotations

from firmware_sim.fixedpoint import abs_sat32, clamp, interp_q15, isqrt_u64, sat16, sat32, sat64
from protocol.image import (
    OBSERVER_MAX_STATES,
    ControllerImage,
    DirectionCoefficients,
    FeatureFlag,
)
from protocol.modes import ControlMode
from protocol.scaling import (
    ALPHA_ONE,
    GAIN_FRAC_BITS,
    INT32_MAX,
    INTEGRATOR_FRAC_BITS,
    POSITION_ERROR_SHIFT,
    Q15_FRAC_BITS,
    Q31_FRAC_BITS,
)

_HALF_GAIN = 1 << (GAIN_FRAC_BITS - 1)
_HALF_Q31 = 1 << (Q31_FRAC_BITS - 1)
_INTEG_TO_Q31 = INTEGRATOR_FRAC_BITS - Q31_FRAC_BITS  # 16
_GAIN_TO_INTEG = GAIN_FRAC_BITS + Q31_FRAC_BITS - INTEGRATOR_FRAC_BITS  # 7
_POS_GAIN_SHIFT = Q31_FRAC_BITS - POSITION_ERROR_SHIFT  # 23

_SPEED = int(ControlMode.SPEED)
_POSITION = int(ControlMode.POSITION)
_TORQUE = int(ControlMode.TORQUE)
# Feature bits as plain ints: '&' with an IntFlag member runs Python-level enum code (~0.7 µs),
# seven times a tick, more than the rest of the PID arithmetic.
_VARIABLE_INTEGRAL = int(FeatureFlag.VARIABLE_INTEGRAL)
_INCOMPLETE_DERIVATIVE = int(FeatureFlag.INCOMPLETE_DERIVATIVE)
_ACCEL_FEEDBACK = int(FeatureFlag.ACCEL_FEEDBACK)
_BASE_RELATIVE = int(FeatureFlag.BASE_RELATIVE)
_FEEDFORWARD = int(FeatureFlag.FEEDFORWARD)
_STATIC_ZONE = int(FeatureFlag.STATIC_ZONE)
_ANTI_WINDUP = int(FeatureFlag.ANTI_WINDUP)
_PRESLIDING = int(FeatureFlag.PRESLIDING)
_BASE_DIRECT = int(FeatureFlag.BASE_DIRECT)
_OBSERVER = int(FeatureFlag.OBSERVER)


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


def variable_integral_alpha(e_abs_q31: int, lambda1_q31: int, lambda2_q31: int) -> int:
    """Variable-speed integral coefficient alpha_i (eq 14, erratum fixed: uses |e|).

    Unsigned Q15 with 1.0 == 32768 exactly. The middle branch divides non-negative operands
    and rounds half up (``(((l2-|e|) << 16) // (l2-l1) + 1) >> 1``), so the integral is not
    biased by a truncating division tick after tick.
    """
    if e_abs_q31 <= lambda1_q31:
        return ALPHA_ONE
    if e_abs_q31 >= lambda2_q31:
        return 0
    return ((((lambda2_q31 - e_abs_q31) << 16) // (lambda2_q31 - lambda1_q31)) + 1) >> 1


class FcpidController:
    """One axis' speed controller (with optional outer position loop) as the image runs it.

    Call :meth:`tick` once per control period. After a tick, the attributes named in
    :data:`TELEMETRY_FIELDS` hold that tick's intermediate values (telemetry).
    """

    TELEMETRY_FIELDS = (
        "r_q31", "r_est_q31", "e_q31", "alpha_q15", "u_p_q31", "u_i_q31", "u_d_q31",
        "u_g_q31", "u_pid_q31", "ff_q15", "static_active", "t_yh_q16", "cmd_q15", "obs_q31",
    )
    STATE_FIELDS = (
        "theta", "integ_q47", "u_d_q31", "e_prev_q31", "w_prev_q31", "primed", "r_est_q31",
        "ref_sign", "static_active", "static_ticks", "t_yh_q16", "ps_q31", "obs_u_prev_q31",
    )
    """With the observer, its states ``obs_x`` follow these (:meth:`state`)."""

    __slots__ = (
        "_a_g", "_beta_d", "_ccw", "_cw", "_flags", "_gq_beta", "_ilim", "_kd_t", "_ki_t",
        "_kp", "_kpos_t", "_l1", "_l2", "_lambda_j", "_obs_bound", "_obs_f", "_obs_gain",
        "_obs_rest_gain", "_obs_rows", "_obs_start", "_obs_y", "_omega_g", "_shape", "_sig",
        "_slim", "_str_ccw", "_str_cw", "_tau_g_t", "_tlim", "_tlim_q15", "_tmax", "_tmin",
        "alpha_q15", "cmd_q15", "e_prev_q31", "e_q31", "ff_q15", "image", "integ_q47",
        "obs_q31", "obs_u_prev_q31", "obs_x", "primed", "ps_q31", "r_est_q31", "r_q31",
        "ref_sign", "static_active", "static_ticks", "t_yh_q16", "theta", "u_d_q31",
        "u_g_q31", "u_i_q31", "u_p_q31", "u_pid_q31", "w_prev_q31",
    )

    def __init__(self, image: ControllerImage) -> None:
        self.image = image
        c = image.coefficients
        self._flags = int(c.flags)
        self._kp = c.kp_q23
        # With the observer its friction estimate is the loop's integral action: the integral
        # of eq 13 would integrate the same residual a second time, and two integrators in one
        # loop overshoot (docs/controller.md, "The friction observer").
        self._ki_t = 0 if self._flags & _OBSERVER else c.ki_t_q23
        # The estimate raises the loop's gain beyond the gyro's bandwidth, where the full
        # derivative costs more phase than its lead gives: the observer's loop runs its share of
        # it (Q15 in [0, 1], rounded half up).
        self._kd_t = (c.kd_t_q23 * image.observer.kd_share_q15 + (1 << (Q15_FRAC_BITS - 1))
                      >> Q15_FRAC_BITS) if self._flags & _OBSERVER else c.kd_t_q23
        self._beta_d = c.deriv_beta_q31
        self._l1 = c.lambda1_q31
        self._l2 = c.lambda2_q31
        self._tau_g_t = c.tau_g_t_q23
        self._a_g = c.a_g_q31
        self._omega_g = c.omega_g_q31
        self._kpos_t = c.kpos_t_q31
        self._slim = c.speed_limit_q31
        self._tlim = c.torque_limit_q31
        self._tlim_q15 = c.torque_limit_q31 >> 16
        self._gq_beta = c.gq_beta_q31
        self._lambda_j = c.lambda_j_q16
        self._tmin = c.t_yh_min_q16
        self._tmax = c.t_yh_max_q16
        self._cw = c.cw
        self._ccw = c.ccw
        self._str_cw = image.stribeck_cw
        self._str_ccw = image.stribeck_ccw
        self._sig = image.sigmoid
        self._shape = image.presliding_shape
        # Without anti-windup the integrator still saturates (at the Q31 output range), never wraps.
        limit_q31 = c.torque_limit_q31 if self._flags & _ANTI_WINDUP else INT32_MAX
        self._ilim = limit_q31 << _INTEG_TO_Q31
        o = image.observer
        n = o.states if self._flags & _OBSERVER else 0
        m = OBSERVER_MAX_STATES
        # The model's rows with their non-zero entries only, each row ending with the two
        # input coefficients (the previous and this tick's model input): the same sums in the
        # same order as the C loop over every entry, since zero terms add nothing.
        self._obs_rows = tuple(
            (tuple((j, o.phi_q23[i * m + j]) for j in range(n) if o.phi_q23[i * m + j]),
             o.gamma_prev_q23[i], o.gamma_new_q23[i]) for i in range(n))
        self._obs_gain = tuple(o.gain_q23[:n])
        self._obs_rest_gain = tuple(o.rest_gain_q23[:n])
        self._obs_start = tuple((o.start_mask >> i) & 1 for i in range(n))
        self._obs_y, self._obs_f, self._obs_bound = o.measured, o.disturbance, o.bound_q31
        self.theta = 0
        self.reset()

    def reset(self) -> None:
        """Clear the loop state (not the integrated angle): what entering closed loop does."""
        self.integ_q47 = 0
        self.u_d_q31 = 0
        self.e_prev_q31 = 0
        self.w_prev_q31 = 0
        self.primed = False
        self.r_est_q31 = 0
        self.ref_sign = 0
        self.static_active = False
        self.static_ticks = 0
        self.t_yh_q16 = 0
        self.ps_q31 = 0
        self.obs_x = [0] * len(self._obs_gain)
        self.obs_u_prev_q31 = 0
        self.obs_q31 = 0
        self.r_q31 = self.e_q31 = 0
        self.alpha_q15 = ALPHA_ONE
        self.u_p_q31 = self.u_i_q31 = self.u_g_q31 = self.u_pid_q31 = 0
        self.ff_q15 = self.cmd_q15 = 0

    def feedforward_q15(self, sign: int, speed_est_q31: int, static_ticks: int | None,
                        t_yh_q16: int) -> int:
        """Friction feed-forward (signed Q15) for commanded direction ``sign`` (+1 cw, -1 ccw).

        ``static_ticks`` is the time since start-up while in the static zone (None: dynamic
        zone); ``speed_est_q31`` the closed-loop speed estimate G_q·r. The estimate is taken in
        the commanded direction and floored at zero: while it still points the old way after a
        reversal the axis is near standstill, where eq 7 gives f_max. Used by :meth:`tick` and by
        ``fcpid image inspect`` so both evaluate the same integer path.
        """
        d = self._cw if sign > 0 else self._ccw
        if static_ticks is not None:
            mag = static_zone_q15(self._sig, d.f_max_q15, static_ticks, t_yh_q16)
            if mag is not None:
                return mag if sign > 0 else -mag
        w = speed_est_q31 if sign > 0 else -speed_est_q31
        w = 0 if w < 0 else (INT32_MAX if w > INT32_MAX else w)
        mag = stribeck_q15(self._str_cw if sign > 0 else self._str_ccw, d, w)
        return mag if sign > 0 else -mag

    def tick(self, gyro_q31: int, mode: int, ref: int, pos_ref: int = 0,
             base_rate_q31: int = 0) -> int:
        """Run one control period; returns the torque command (Q15 of full-scale torque).

        ``gyro_q31``: measured inertial speed (Q31). ``mode``: a :class:`ControlMode`.
        ``ref``: SPEED -> speed reference (Q31); POSITION -> the trajectory's speed (Q31), added to
        the position loop's output and driving the friction feed-forward; TORQUE -> torque
        command (Q15); DISABLED -> ignored.
        ``pos_ref``: POSITION only, target integrated angle (int64 angle units).
        ``base_rate_q31``: the base's inertial rate as the drive estimates it (Q31; see
        :mod:`firmware_sim.sensing`), used by the feed-forward when BASE_RELATIVE is set.
        """
        w = gyro_q31
        theta = self.theta + w
        if theta > 0x7FFFFFFFFFFFFFFF or theta < -0x8000000000000000:
            theta = sat64(theta)
        self.theta = theta

        if mode != _SPEED and mode != _POSITION:
            self.reset()
            if mode == _TORQUE:
                lim = self._tlim_q15
                cmd = lim if ref > lim else -lim if ref < -lim else ref
            else:
                cmd = 0
            self.cmd_q15 = cmd
            return cmd

        flags = self._flags
        slim = self._slim
        tlim = self._tlim
        if mode == _POSITION:
            # Outer position loop: r = v_ff + kpos*T*(theta_ref - theta); eq-free, paper §5.
            e_theta = sat64(pos_ref - theta)
            e_pos = sat32((e_theta + (1 << (POSITION_ERROR_SHIFT - 1))) >> POSITION_ERROR_SHIFT)
            r = ref + ((self._kpos_t * e_pos + (1 << (_POS_GAIN_SHIFT - 1))) >> _POS_GAIN_SHIFT)
        else:
            r = ref
        r = slim if r > slim else -slim if r < -slim else r
        e = r - w
        e = 0x7FFFFFFF if e > 0x7FFFFFFF else -0x80000000 if e < -0x80000000 else e

        # Proportional: Q8.23 * Q31 -> Q31.
        u_p = (self._kp * e + _HALF_GAIN) >> GAIN_FRAC_BITS
        u_p = 0x7FFFFFFF if u_p > 0x7FFFFFFF else -0x80000000 if u_p < -0x80000000 else u_p

        # Integral, eqs 14-15. Erratum: eq 14 must use |e|. Eq 15 is read as the recursive
        # variable-speed integral S(n) = S(n-1) + alpha_i(n)*e(n): the printed sum gives every
        # past error full weight, which would undo eq 14 one tick later.
        if flags & _VARIABLE_INTEGRAL:
            alpha = variable_integral_alpha(abs_sat32(e), self._l1, self._l2)
            ie = (alpha * e + (1 << 14)) >> 15
        else:
            alpha = ALPHA_ONE
            ie = e
        inc = (self._ki_t * ie + (1 << (_GAIN_TO_INTEG - 1))) >> _GAIN_TO_INTEG  # Q54 -> Q47
        ilim = self._ilim
        integ_old = self.integ_q47
        integ = integ_old + inc
        integ = ilim if integ > ilim else -ilim if integ < -ilim else integ
        u_i = (integ + (1 << (_INTEG_TO_Q31 - 1))) >> _INTEG_TO_Q31

        # Derivative on the error; eq 16 as the recursive first-order filter
        # u_d(n) = u_d(n-1) + (1-alpha_d)(v(n) - u_d(n-1)), v = (k_d/T)*de (erratum: eq 16 indices).
        de = e - self.e_prev_q31
        de = 0x7FFFFFFF if de > 0x7FFFFFFF else -0x80000000 if de < -0x80000000 else de
        v = (self._kd_t * de + _HALF_GAIN) >> GAIN_FRAC_BITS
        v = 0x7FFFFFFF if v > 0x7FFFFFFF else -0x80000000 if v < -0x80000000 else v
        if flags & _INCOMPLETE_DERIVATIVE:
            u_d = self.u_d_q31
            u_d += (self._beta_d * (v - u_d) + _HALF_Q31) >> Q31_FRAC_BITS
        else:
            u_d = v

        # Nonlinear acceleration feedback, eq 17 (erratum: the speed condition is |w| <= w_g).
        u_g = 0
        if flags & _ACCEL_FEEDBACK and self.primed:
            dw = sat32(w - self.w_prev_q31)
            tg = sat32((self._tau_g_t * dw + _HALF_GAIN) >> GAIN_FRAC_BITS)
            a_g = self._a_g
            if abs_sat32(w) <= self._omega_g:
                if tg >= a_g:
                    u_g = tg - a_g
                elif tg <= -a_g:
                    u_g = tg + a_g

        u_pid = u_p + u_i + u_d - u_g
        u_pid = tlim if u_pid > tlim else -tlim if u_pid < -tlim else u_pid

        obs = 0
        if self._obs_gain:
            # held at rest (no speed commanded, no base motion estimated) the slow gain: the
            # friction then changes only as a load does, and the gyro's noise would reach the
            # command through the full gain
            rest = (ref if mode == _POSITION else r) == 0 and base_rate_q31 == 0
            obs = self._observer_correct(w, self._obs_rest_gain if rest else self._obs_gain)

        # Friction feed-forward from the reference through G_q (Fig. 1b), segment model eq 11.
        # Its input is the *reference* speed: in position mode the trajectory's own speed
        # (``ref``), never the position loop's output, which carries feedback and would turn the
        # friction model into the friction feedback of Fig. 1a.
        ff_ref = ref if mode == _POSITION else r
        direct = flags & _BASE_DIRECT and flags & _BASE_RELATIVE
        if flags & _BASE_RELATIVE and not direct:
            # Friction acts on the speed relative to the base, r - w_b. It passes G_q with the
            # reference, which also smooths the encoder's per-tick quantisation.
            ff_ref -= base_rate_q31
        ff_ref = slim if ff_ref > slim else -slim if ff_ref < -slim else ff_ref
        r_est = self.r_est_q31
        r_est += (self._gq_beta * (ff_ref - r_est) + _HALF_Q31) >> Q31_FRAC_BITS
        self.r_est_q31 = r_est
        w_ff = r_est
        if direct:
            # BASE_DIRECT: the base rate is a measurement; only the reference passes G_q.
            w_ff = r_est - base_rate_q31
            w_ff = slim if w_ff > slim else -slim if w_ff < -slim else w_ff
            moving = ff_ref != 0 or base_rate_q31 != 0
        else:
            moving = ff_ref != 0
        # The direction is that of the estimated motion: t_0 of a reversal is when the estimated
        # speed passes zero (paper §3.1), not the instant the reference jumps.
        sign = ((w_ff > 0) - (w_ff < 0)) if moving else 0
        ff = 0
        if flags & _FEEDFORWARD and flags & _PRESLIDING:
            # Beyond the paper: the pre-sliding state follows the estimated travel (one tick of
            # w_ff), bounded by eq 7 at the estimated speed; it replaces the static zone. The
            # G_q lag's rounding stalls a few LSB from zero (beta*|r_est| <= 2**30); that is no
            # travel, or the state would creep towards the bound while the axis holds still.
            w_abs = w_ff if w_ff > 0 else -w_ff
            if self._gq_beta * w_abs > _HALF_Q31:
                d = self._cw if w_ff > 0 else self._ccw
                bound = stribeck_q15(self._str_cw if w_ff > 0 else self._str_ccw, d,
                                     w_abs) << 16
                if bound > 0:
                    self.ps_q31 = presliding_step_q31(self.ps_q31, w_ff, bound,
                                                      d.presliding_k_q23, self._shape)
            ff = (self.ps_q31 + (1 << 15)) >> 16
            self.static_active = False
        elif sign and flags & _FEEDFORWARD:
            if sign != self.ref_sign and flags & _STATIC_ZONE:
                # Start-up or reversal (t_0): restart the static zone, eq 12 from |u_pid| now.
                self.static_active = True
                self.static_ticks = 0
                self.t_yh_q16 = transition_ticks_q16(
                    u_pid if u_pid >= 0 else -u_pid, self._lambda_j, self._tmin, self._tmax
                )
            if self.static_active:
                d = self._cw if sign > 0 else self._ccw
                mag = static_zone_q15(self._sig, d.f_max_q15, self.static_ticks, self.t_yh_q16)
                if mag is None:
                    self.static_active = False  # t > t_yh: switch to the dynamic zone (eq 11)
                else:
                    self.static_ticks += 1
                    ff = mag if sign > 0 else -mag
            if not self.static_active:
                ff = self.feedforward_q15(sign, w_ff, None, 0)
        else:
            self.static_active = False
        self.ref_sign = sign

        u_raw = u_pid + (ff << 16) + obs
        u = tlim if u_raw > tlim else -tlim if u_raw < -tlim else u_raw
        if flags & _ANTI_WINDUP and (
            (u_raw > tlim and inc > 0) or (u_raw < -tlim and inc < 0)
        ):
            # Conditional integration: the output saturates in the direction the integrator is
            # pushing, so this tick's increment is dropped and the output recomputed without it.
            integ = integ_old
            u_i = (integ + (1 << (_INTEG_TO_Q31 - 1))) >> _INTEG_TO_Q31
            u_pid = u_p + u_i + u_d - u_g
            u_pid = tlim if u_pid > tlim else -tlim if u_pid < -tlim else u_pid
            u_raw = u_pid + (ff << 16) + obs
            u = tlim if u_raw > tlim else -tlim if u_raw < -tlim else u_raw
        self.integ_q47 = integ
        cmd = (u + (1 << 15)) >> 16
        cmd = 32767 if cmd > 32767 else cmd
        if self._obs_gain:
            # The model's input is the torque commanded less the look-up feed-forward: the
            # observer estimates the friction the look-up leaves, never counts it twice.
            self._observer_predict(sat32((cmd - ff) << 16))

        self.u_d_q31 = u_d
        self.e_prev_q31 = e
        self.w_prev_q31 = w
        self.primed = True
        self.r_q31 = r
        self.e_q31 = e
        self.alpha_q15 = alpha
        self.u_p_q31 = u_p
        self.u_i_q31 = u_i
        self.u_g_q31 = u_g
        self.u_pid_q31 = u_pid
        self.ff_q15 = ff
        self.obs_q31 = obs
        self.cmd_q15 = cmd
        return cmd

    def _observer_correct(self, gyro_q31: int, gain: tuple[int, ...]) -> int:
        """The observer's correction with this tick's gyro sample (Q31 speed): every state moves
        by its gain times the innovation (gyro minus the measured state, saturated to int32;
        the products Q8.23 x Q31 rounded half up to Q31, the sums saturated to int32), with
        ``gain`` (the moving or the rest gain, Q8.23). On the loop's first tick the states start
        as ``start_mask`` says. Returns the friction estimate clamped to ±bound (Q31 of
        full-scale torque); the state itself is not clamped (the model's ramp state would wind
        up against a clamped one)."""
        x = self.obs_x
        if not self.primed:
            for i, starts in enumerate(self._obs_start):
                x[i] = gyro_q31 if starts else 0
            self.obs_u_prev_q31 = 0
        innovation = sat32(gyro_q31 - x[self._obs_y])
        for i, k in enumerate(gain):
            x[i] = sat32(x[i] + ((k * innovation + _HALF_GAIN) >> GAIN_FRAC_BITS))
        bound = self._obs_bound
        f = x[self._obs_f]
        return bound if f > bound else -bound if f < -bound else f

    def _observer_predict(self, u_model_q31: int) -> None:
        """The observer's prediction to the next tick: x <- phi x + gamma_prev u(n-1) + gamma_new
        u(n), ``u_model_q31`` this tick's model input (Q31 torque, saturated to int32: the
        command less a feed-forward of the other sign can pass full scale). Each product is
        rounded half up to Q31 on its own (so a row's sum stays far inside int64), the row
        saturated to int32."""
        x = self.obs_x
        u_prev = self.obs_u_prev_q31
        self.obs_x = [sat32(sum((c * x[j] + _HALF_GAIN) >> GAIN_FRAC_BITS for j, c in row)
                            + ((g_prev * u_prev + _HALF_GAIN) >> GAIN_FRAC_BITS)
                            + ((g_new * u_model_q31 + _HALF_GAIN) >> GAIN_FRAC_BITS))
                      for row, g_prev, g_new in self._obs_rows]
        self.obs_u_prev_q31 = u_model_q31

    def telemetry(self) -> dict[str, int]:
        """This tick's intermediate values, by :data:`TELEMETRY_FIELDS` name."""
        return {name: int(getattr(self, name)) for name in self.TELEMETRY_FIELDS}

    def state(self) -> dict[str, int]:
        """The loop state carried to the next tick, by :data:`STATE_FIELDS` name, then the
        observer's states as ``obs_x0``, ``obs_x1``, ... (none without the observer)."""
        state = {name: int(getattr(self, name)) for name in self.STATE_FIELDS}
        state.update({f"obs_x{i}": v for i, v in enumerate(self.obs_x)})
        return state

