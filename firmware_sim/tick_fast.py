"""The controller image's tick with the fixed-point primitives inlined by hand: what the
``python`` engine runs (:mod:`firmware_sim.engines`).

The same algorithm, the same integers, as the reference
:meth:`firmware_sim.controller.FcpidController.tick`, which reads as named steps calling
:mod:`firmware_sim.fixedpoint`; a function call costs about as much as the arithmetic it
wraps, so this one writes every clamp and rounding out in place (4.4 µs a tick against 6.9
on the FCPID preset; 11.5 against 13.8 with the observer, whose rows both evaluate alike). The
conformance vectors and ``tests/firmware_sim/test_tick_fast.py`` (random images and inputs,
tick by tick, state and telemetry) pin it to the reference. Change the reference first.
"""

from __future__ import annotations

from firmware_sim.controller import (
    _ACCEL_FEEDBACK,
    _ANTI_WINDUP,
    _BASE_DIRECT,
    _BASE_RELATIVE,
    _FEEDFORWARD,
    _GAIN_TO_INTEG,
    _HALF_GAIN,
    _HALF_Q31,
    _INCOMPLETE_DERIVATIVE,
    _INTEG_TO_Q31,
    _POS_GAIN_SHIFT,
    _POSITION,
    _PRESLIDING,
    _SPEED,
    _STATIC_ZONE,
    _TORQUE,
    _VARIABLE_INTEGRAL,
    FcpidController,
    variable_integral_alpha,
)
from firmware_sim.fixedpoint import abs_sat32, sat32, sat64
from firmware_sim.friction_q15 import (
    presliding_step_q31,
    static_zone_q15,
    stribeck_q15,
    transition_ticks_q16,
)
from protocol.scaling import ALPHA_ONE, GAIN_FRAC_BITS, POSITION_ERROR_SHIFT, Q31_FRAC_BITS


class FastFcpidController(FcpidController):
    """:class:`~firmware_sim.controller.FcpidController` with its tick inlined."""

    __slots__ = ()

    def tick(self, gyro_q31: int, mode: int, ref: int, pos_ref: int = 0,
             base_rate_q31: int = 0) -> int:
        """:meth:`FcpidController.tick <firmware_sim.controller.FcpidController.tick>`, the
        same arguments and the same integers, inlined."""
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

