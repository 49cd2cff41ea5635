"""The FCPID controller image's tick: integers only, bit-exact, one call per control period.

The state after N ticks is a pure function of the image and the N input tuples
``(gyro_q31, mode, ref, pos_ref, base_rate_q31)`` (the contract: docs/architecture.md §5).
Paper equations are cited where they are implemented; the paper's errata
(docs/architecture.md §10) are noted where the code departs from the printed text.

Formats (see ``protocol.scaling``): speeds Q31 of full-scale speed, torque terms Q31 of
full-scale torque, command and LUTs Q15, gains Q8.23, integrator Q16.47 in int64, integrated
angle int64 in units of one speed LSB times one period. All right shifts round half up except
the LUT position computations, which truncate (documented at each).

:class:`FcpidController` is the reference: its tick is written in named steps that call the
primitives of :mod:`firmware_sim.fixedpoint`, as the C port's ``fcpid_tick`` does. The
``python`` engine runs :class:`firmware_sim.tick_fast.FastFcpidController`, the same tick with
the primitives inlined by hand for speed; the conformance vectors and
``tests/firmware_sim/test_tick_fast.py`` pin the two to each other bit for bit.
"""

from __future__ import annotations

from firmware_sim.fixedpoint import (
    abs_sat32,
    clamp,
    mul_shift_sat32,
    q31_sub,
    rshift_round,
    sat32,
    sat64,
)
from firmware_sim.friction_q15 import (
    presliding_step_q31,
    static_zone_q15,
    stribeck_q15,
    transition_ticks_q16,
)
from protocol.image import (
    OBSERVER_MAX_STATES,
    ControllerImage,
    FeatureFlag,
)
from protocol.modes import ControlMode
from protocol.scaling import (
    ALPHA_ONE,
    GAIN_FRAC_BITS,
    INT16_MAX,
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
        self.theta = sat64(self.theta + w)
        if mode != _SPEED and mode != _POSITION:
            return self._open_loop(mode, ref)
        r = self._speed_reference(mode, ref, pos_ref)
        e = q31_sub(r, w)
        u_p = mul_shift_sat32(self._kp, e, GAIN_FRAC_BITS)
        alpha, inc = self._integral_increment(e)
        integ_old = self.integ_q47
        integ = clamp(integ_old + inc, -self._ilim, self._ilim)
        u_d = self._derivative(e)
        u_g = self._acceleration_feedback(w)
        u_pid = self._pid_sum(u_p, integ, u_d, u_g)
        obs = 0
        if self._obs_gain:
            # held at rest (no speed commanded, no base motion estimated) the slow gain: the
            # friction then changes only as a load does, and the gyro's noise would reach the
            # command through the full gain
            rest = (ref if mode == _POSITION else r) == 0 and base_rate_q31 == 0
            obs = self._observer_correct(w, self._obs_rest_gain if rest else self._obs_gain)
        # The feed-forward's input is the *reference* speed: in position mode the trajectory's
        # own speed (``ref``), never the position loop's output, which carries feedback and
        # would turn the friction model into the friction feedback of Fig. 1a.
        ff = self._feedforward(ref if mode == _POSITION else r, base_rate_q31, u_pid)
        u_raw = u_pid + (ff << 16) + obs
        if self._flags & _ANTI_WINDUP and (
                (u_raw > self._tlim and inc > 0) or (u_raw < -self._tlim and inc < 0)):
            # Conditional integration: the output saturates in the direction the integrator is
            # pushing, so this tick's increment is dropped and the output recomputed without it.
            integ = integ_old
            u_pid = self._pid_sum(u_p, integ, u_d, u_g)
            u_raw = u_pid + (ff << 16) + obs
        self.integ_q47 = integ
        u = clamp(u_raw, -self._tlim, self._tlim)
        cmd = min(rshift_round(u, 16), INT16_MAX)
        if self._obs_gain:
            # The model's input is the torque commanded less the look-up feed-forward: the
            # observer estimates the friction the look-up leaves, never counts it twice.
            self._observer_predict(sat32((cmd - ff) << 16))
        self.u_d_q31, self.e_prev_q31, self.w_prev_q31, self.primed = u_d, e, w, True
        self.r_q31, self.e_q31, self.alpha_q15, self.u_p_q31 = r, e, alpha, u_p
        self.u_i_q31, self.u_g_q31, self.u_pid_q31 = rshift_round(integ, _INTEG_TO_Q31), u_g, u_pid
        self.ff_q15, self.obs_q31, self.cmd_q15 = ff, obs, cmd
        return cmd

    def _open_loop(self, mode: int, ref: int) -> int:
        """TORQUE (``ref`` Q15, clamped to the torque limit) or DISABLED (0): the loop state
        is cleared, as entering closed loop expects."""
        self.reset()
        cmd = clamp(ref, -self._tlim_q15, self._tlim_q15) if mode == _TORQUE else 0
        self.cmd_q15 = cmd
        return cmd

    def _speed_reference(self, mode: int, ref: int, pos_ref: int) -> int:
        """The speed loop's reference (Q31), clamped to the speed limit. POSITION: the outer
        loop r = v_ff + kpos·T·(theta_ref - theta) (paper §5), the angle error shifted by
        POSITION_ERROR_SHIFT to Q31 (rounded half up, saturated), times the Q0.31 gain."""
        r = ref
        if mode == _POSITION:
            e_pos = sat32(rshift_round(sat64(pos_ref - self.theta), POSITION_ERROR_SHIFT))
            r = ref + rshift_round(self._kpos_t * e_pos, _POS_GAIN_SHIFT)
        return clamp(r, -self._slim, self._slim)

    def _integral_increment(self, e: int) -> tuple[int, int]:
        """Eqs 14-15: (alpha_i in Q15, the integrator's increment in Q16.47). Erratum: eq 14
        must use |e|. Eq 15 is read as the recursive variable-speed integral S(n) = S(n-1) +
        alpha_i(n)·e(n): the printed sum gives every past error full weight, which would undo
        eq 14 one tick later. Q8.23 × Q31 = Q54, rounded half up to Q47."""
        alpha = ALPHA_ONE
        ie = e
        if self._flags & _VARIABLE_INTEGRAL:
            alpha = variable_integral_alpha(abs_sat32(e), self._l1, self._l2)
            ie = rshift_round(alpha * e, Q15_FRAC_BITS)
        return alpha, rshift_round(self._ki_t * ie, _GAIN_TO_INTEG)

    def _derivative(self, e: int) -> int:
        """The derivative on the error (Q31): v = (k_d/T)·de, and with INCOMPLETE_DERIVATIVE
        eq 16 as the recursive first-order filter u_d(n) = u_d(n-1) + (1-alpha_d)(v(n) -
        u_d(n-1)) (erratum: eq 16's indices), its step rounded half up."""
        v = mul_shift_sat32(self._kd_t, q31_sub(e, self.e_prev_q31), GAIN_FRAC_BITS)
        if not self._flags & _INCOMPLETE_DERIVATIVE:
            return v
        return self.u_d_q31 + rshift_round(self._beta_d * (v - self.u_d_q31), Q31_FRAC_BITS)

    def _acceleration_feedback(self, w: int) -> int:
        """Eq 17's nonlinear acceleration feedback (Q31; erratum: the speed condition is |w| <=
        w_g): tau_g times the speed's change, less its dead band a_g, below w_g only; 0 on the
        loop's first tick."""
        if not (self._flags & _ACCEL_FEEDBACK and self.primed):
            return 0
        tg = mul_shift_sat32(self._tau_g_t, q31_sub(w, self.w_prev_q31), GAIN_FRAC_BITS)
        if abs_sat32(w) > self._omega_g:
            return 0
        if tg >= self._a_g:
            return tg - self._a_g
        if tg <= -self._a_g:
            return tg + self._a_g
        return 0

    def _pid_sum(self, u_p: int, integ_q47: int, u_d: int, u_g: int) -> int:
        """Eq 13's output (Q31): u_p + u_i + u_d - u_g, the integrator rounded half up to Q31,
        clamped to the torque limit."""
        u_i = rshift_round(integ_q47, _INTEG_TO_Q31)
        return clamp(u_p + u_i + u_d - u_g, -self._tlim, self._tlim)

    def _feedforward(self, ff_ref: int, base_rate_q31: int, u_pid: int) -> int:
        """The friction feed-forward (signed Q15) from the reference speed through G_q (Fig.
        1b): the pre-sliding state, or the segment model of eq 11 (the static zone after each
        start-up and reversal, then eq 7), in the direction of the estimated motion. Updates
        the G_q state, the pre-sliding state and the static zone's."""
        flags = self._flags
        direct = flags & _BASE_DIRECT and flags & _BASE_RELATIVE
        if flags & _BASE_RELATIVE and not direct:
            # Friction acts on the speed relative to the base, r - w_b. It passes G_q with the
            # reference, which also smooths the encoder's per-tick quantisation.
            ff_ref -= base_rate_q31
        ff_ref = clamp(ff_ref, -self._slim, self._slim)
        self.r_est_q31 += rshift_round(self._gq_beta * (ff_ref - self.r_est_q31), Q31_FRAC_BITS)
        w_ff = self.r_est_q31
        moving = ff_ref != 0
        if direct:
            # BASE_DIRECT: the base rate is a measurement; only the reference passes G_q.
            w_ff = clamp(w_ff - base_rate_q31, -self._slim, self._slim)
            moving = moving or base_rate_q31 != 0
        # The direction is that of the estimated motion: t_0 of a reversal is when the estimated
        # speed passes zero (paper §3.1), not the instant the reference jumps.
        sign = ((w_ff > 0) - (w_ff < 0)) if moving else 0
        ff = 0
        if flags & _FEEDFORWARD and flags & _PRESLIDING:
            ff = self._presliding_feedforward(w_ff)
            self.static_active = False
        elif sign and flags & _FEEDFORWARD:
            if sign != self.ref_sign and flags & _STATIC_ZONE:
                # Start-up or reversal (t_0): restart the static zone, eq 12 from |u_pid| now.
                self.static_active, self.static_ticks = True, 0
                self.t_yh_q16 = transition_ticks_q16(abs(u_pid), self._lambda_j, self._tmin,
                                                     self._tmax)
            ff = self.feedforward_q15(sign, w_ff, self.static_ticks if self.static_active
                                      else None, self.t_yh_q16)
            if self.static_active:
                if self._static_zone_over():
                    self.static_active = False  # t > t_yh: switch to the dynamic zone (eq 11)
                else:
                    self.static_ticks += 1
        else:
            self.static_active = False
        self.ref_sign = sign
        return ff

    def _static_zone_over(self) -> bool:
        """The static zone ends at this tick (eq 11's switch: ``ticks << 16 > t_yh_q16``)."""
        return self.static_ticks << 16 > self.t_yh_q16

    def _presliding_feedforward(self, w_ff: int) -> int:
        """Beyond the paper: the pre-sliding state follows the estimated travel (one tick of
        w_ff), bounded by eq 7 at the estimated speed (Q15, rounded half up). The G_q lag's
        rounding stalls a few LSB from zero (beta·|r_est| <= 2**30); that is no travel, or the
        state would creep towards the bound while the axis holds still."""
        w_abs = abs(w_ff)
        if self._gq_beta * w_abs > _HALF_Q31:
            d = self._cw if w_ff > 0 else self._ccw
            bound = stribeck_q15(self._str_cw if w_ff > 0 else self._str_ccw, d, w_abs) << 16
            if bound > 0:
                self.ps_q31 = presliding_step_q31(self.ps_q31, w_ff, bound,
                                                  d.presliding_k_q23, self._shape)
        return rshift_round(self.ps_q31, 16)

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

