"""Float design model: the segment friction model (eqs 2-12) and a float reference controller.

This is the oracle the fixed-point image is tested against and the source the LUTs are sampled
from. Everything here is SI units and float64; nothing here runs on the drive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.observer_model import estimate_bound_nm, kalman_gains, observer_model
from host.params import ControllerParams
from protocol.image import FeatureFlag, FrictionParams
from protocol.modes import ControlMode
from protocol.scaling import Scalings


@dataclass(frozen=True)
class SegmentFrictionModel:
    """Segment friction model of one direction (paper §3), magnitudes in SI units.

    ``friction``: breakaway f_max, Coulomb f_k (N·m), Stribeck speed omega_s (rad/s), viscous
    m_v (N·m·s/rad). ``f_yh``: the sigmoid's value at t_yh (0.5 < f_yh < 1, eq 4).
    ``lambda_j``: eq 12's adjustment factor (s·sqrt(N·m)).
    """

    friction: FrictionParams
    f_yh: float
    lambda_j: float

    @property
    def k1(self) -> float:
        """Eq 6: k1 = f_max / (1 - 2 f_yh), N·m."""
        return self.friction.f_max / (1.0 - 2.0 * self.f_yh)

    @property
    def k2(self) -> float:
        """Eq 6: k2 = 2 / (2 f_yh - 1), dimensionless."""
        return 2.0 / (2.0 * self.f_yh - 1.0)

    def k3(self, t_yh: float) -> float:
        """Eqs 4 and 2: k3 = c = ln(f_yh / (1 - f_yh)) / t_yh, 1/s."""
        return math.log(self.f_yh / (1.0 - self.f_yh)) / t_yh

    def m_sta(self, t: float, t_yh: float) -> float:
        """Eq 2: static-zone friction magnitude t seconds after start-up, N·m (0 at t=0,
        f_max at t=t_yh)."""
        return self.k1 + self.k2 * self.friction.f_max / (1.0 + math.exp(-self.k3(t_yh) * t))

    def m_dyna(self, omega: float) -> float:
        """Eq 7: Stribeck friction at speed omega (rad/s), signed like omega, N·m."""
        if omega == 0.0:
            return 0.0
        return math.copysign(stribeck_magnitude(self.friction, abs(omega)), omega)

    @property
    def f_ms(self) -> float:
        """Eq 10 intercept of this direction (:func:`eq10_intercept`), N·m."""
        return eq10_intercept(self.friction.f_max, self.friction.f_k)

    def t_yh(self, u_in: float) -> float:
        """Eq 12: transition time lambda_J / sqrt(u_in), s (u_in in N·m, > 0)."""
        return self.lambda_j / math.sqrt(u_in)


def eq10_intercept(f_max: float, f_k: float) -> float:
    """Eq 10: e^-1 f_max + (1 - e^-1) f_k, eq 7 less its viscous term at w = omega_s (the paper
    rounds to 0.3679/0.6321), N·m."""
    e1 = math.exp(-1.0)
    return e1 * f_max + (1.0 - e1) * f_k


def stribeck_magnitude(f: FrictionParams, w_abs: float) -> float:
    """|M_dyna| of eq 7 at speed magnitude w_abs >= 0 (the limit f_max at w -> 0+), N·m."""
    return f.f_k + (f.f_max - f.f_k) * math.exp(-((w_abs / f.omega_s) ** 2)) + f.m_v * w_abs


def m_dyna_slope(friction: FrictionParams, speed: float) -> float:
    """d|M_dyna|/d|omega| of eq 7 at the magnitude ``speed`` (rad/s), N·m·s/rad: negative
    where friction weakens with speed (the Stribeck region), m_v far above omega_s."""
    x = abs(speed) / friction.omega_s
    return (friction.m_v
            - 2.0 * (friction.f_max - friction.f_k) * x / friction.omega_s * math.exp(-x * x))


def dahl_step(state: float, travel: float, bound: float, stiffness: float,
              exponent: float) -> float:
    """One step of the pre-sliding feed-forward (PRESLIDING), float: Dahl's law
    dF/dx = stiffness·(1 - s·F/bound)**i over the signed ``travel`` (rad), the state first
    clamped on the side of travel (s·F <= bound; the trailing side keeps what the other
    direction's bound allowed) and the step ending on the bound at most (N·m, N·m/rad).
    Written as the image computes it: v = min(bound - s·F, 2·bound)/(2·bound) in [0, 1] and a
    step of 2**i·stiffness·|travel|·v**i. A bound <= 0 (no friction) leaves the state as it
    is, as the image does."""
    if travel == 0.0 or bound <= 0.0:
        return state
    sign = 1.0 if travel > 0 else -1.0
    if sign * state > bound:
        state = sign * bound
    v = min(bound - sign * state, 2.0 * bound) / (2.0 * bound)
    state += sign * (2.0 ** exponent) * stiffness * abs(travel) * v ** exponent
    return sign * bound if sign * state > bound else state


def static_shape(tau: float, f_yh: float) -> float:
    """M_sta / f_max as a function of tau = t / t_yh in [0, 1] (independent of t_yh, f_max)."""
    big_l = math.log(f_yh / (1.0 - f_yh))
    return (1.0 / (1.0 + math.exp(-big_l * tau)) - 0.5) * 2.0 / (2.0 * f_yh - 1.0)


def models(params: ControllerParams) -> tuple[SegmentFrictionModel, SegmentFrictionModel]:
    """The (cw, ccw) segment models of a parameter set."""
    return (
        SegmentFrictionModel(params.cw, params.f_yh, params.lambda_j),
        SegmentFrictionModel(params.ccw, params.f_yh, params.lambda_j),
    )


class FloatFcpid:
    """Float64 reference of the whole controller (eq 18 plus feed-forward), SI units.

    Same structure and decisions as :class:`firmware_sim.controller.FcpidController`; used as the
    oracle in tests. ``tick`` takes the measured speed (rad/s), a :class:`ControlMode`, the
    reference (rad/s in SPEED/POSITION, N·m in TORQUE) and the position target (rad).
    """

    def __init__(self, params: ControllerParams, period_s: float | None = None) -> None:
        self.p = params
        self.period = params.period_s if period_s is None else period_s
        self.cw, self.ccw = models(params)
        self.flags = params.features
        self.alpha_d = params.t_f / (params.t_f + self.period)
        self.gq_beta = 1.0 - math.exp(-2.0 * math.pi * params.loop_bandwidth_hz * self.period)
        anti_windup = bool(self.flags & FeatureFlag.ANTI_WINDUP)
        self.i_limit = params.torque_limit_nm if anti_windup else params.torque_fs_nm
        self.observer = None
        if self.flags & FeatureFlag.OBSERVER:
            scalings = Scalings(speed_fs_rad_s=params.speed_fs_rad_s,
                                torque_fs_nm=params.torque_fs_nm, period_s=self.period)
            model = observer_model(params.observer, scalings)
            gain, rest_gain = kalman_gains(model, params.observer, scalings)
            self.observer = (model, gain, estimate_bound_nm(params), rest_gain)
        self.theta = 0.0
        self.reset()

    def reset(self) -> None:
        """Clear the loop state (not the integrated angle)."""
        self.integ = 0.0
        self.u_d = 0.0
        self.e_prev = 0.0
        self.w_prev = 0.0
        self.primed = False
        self.r_est = 0.0
        self.ref_sign = 0
        self.static_active = False
        self.static_ticks = 0
        self.t_yh = 0.0
        self.ff = 0.0
        self.ps = 0.0
        self.u_g = 0.0
        self.u_pid = 0.0
        self.cmd = 0.0
        self.obs_x = np.zeros(len(self.observer[0].names)) if self.observer else np.zeros(0)
        self.obs_u_prev = 0.0
        self.obs = 0.0

    def _observer_correct(self, w: float, rest: bool) -> float:
        """The float observer's correction (normalised units, as the image's; the rest gain
        while held at rest); returns the clamped estimate in N·m."""
        model, gain, bound, rest_gain = self.observer
        gain = rest_gain if rest else gain
        y = w / self.p.speed_fs_rad_s
        if not self.primed:
            self.obs_x = np.array([y if model.start_mask >> i & 1 else 0.0
                                   for i in range(len(model.names))])
            self.obs_u_prev = 0.0
        self.obs_x = self.obs_x + gain * (y - self.obs_x[model.measured])
        return min(max(self.obs_x[model.disturbance] * self.p.torque_fs_nm, -bound), bound)

    def _observer_predict(self, u_model_nm: float) -> None:
        model = self.observer[0]
        u = u_model_nm / self.p.torque_fs_nm
        self.obs_x = model.phi @ self.obs_x + model.gamma_prev * self.obs_u_prev \
            + model.gamma_new * u
        self.obs_u_prev = u

    def alpha_i(self, e_abs: float) -> float:
        """Eq 14 with the erratum fixed (|e|)."""
        l1, l2 = self.p.lambda1, self.p.lambda2
        if e_abs <= l1:
            return 1.0
        if e_abs >= l2:
            return 0.0
        return (l2 - e_abs) / (l2 - l1)

    def transition_time(self, u_abs: float) -> float:
        """Eq 12 clamped to [t_yh_min, t_yh_max], s."""
        if u_abs <= 0.0:
            return self.p.t_yh_max_s
        return min(max(self.p.lambda_j / math.sqrt(u_abs), self.p.t_yh_min_s), self.p.t_yh_max_s)

    def feedforward(self, sign: int, speed_est: float, static_t: float | None,
                    t_yh: float) -> float:
        """Signed feed-forward torque (N·m) for commanded direction ``sign``; see the fixed
        version for the meaning of the arguments (``static_t`` in seconds here)."""
        model = self.cw if sign > 0 else self.ccw
        if static_t is not None and static_t <= t_yh:
            return sign * model.m_sta(static_t, t_yh)
        w = max(0.0, sign * speed_est)
        mag = abs(model.m_dyna(w)) if w > 0.0 else model.friction.f_max
        return sign * mag

    def tick(self, w: float, mode: int, ref: float, pos_ref: float = 0.0,
             base_rate: float = 0.0) -> float:
        """One control period; returns the torque command in N·m."""
        p = self.p
        self.theta += w * self.period
        if mode not in (ControlMode.SPEED, ControlMode.POSITION):
            self.reset()
            lim = p.torque_limit_nm
            self.cmd = min(max(ref, -lim), lim) if mode == ControlMode.TORQUE else 0.0
            return self.cmd
        r = ref + p.kpos * (pos_ref - self.theta) if mode == ControlMode.POSITION else ref
        r = min(max(r, -p.speed_limit_rad_s), p.speed_limit_rad_s)
        e, u_p, inc, integ, u_d, u_g = self._pid_terms(w, r)
        lim = p.torque_limit_nm
        u_pid = min(max(u_p + integ + u_d - u_g, -lim), lim)
        ff_ref = ref if mode == ControlMode.POSITION else r
        rest = ff_ref == 0.0 and base_rate == 0.0
        obs = self._observer_correct(w, rest) if self.observer else 0.0
        ff = self._feedforward_step(ff_ref, base_rate, u_pid)
        u_raw = u_pid + ff + obs
        u = min(max(u_raw, -lim), lim)
        if self.flags & FeatureFlag.ANTI_WINDUP and (
            (u_raw > lim and inc > 0) or (u_raw < -lim and inc < 0)
        ):
            integ = self.integ
            u_pid = min(max(u_p + integ + u_d - u_g, -lim), lim)
            u = min(max(u_pid + ff + obs, -lim), lim)
        if self.observer:
            self._observer_predict(u - ff)
        self.obs, self.integ, self.u_d, self.e_prev, self.w_prev = obs, integ, u_d, e, w
        self.primed = True
        self.ff, self.u_g, self.u_pid, self.cmd = ff, u_g, u_pid, u
        return u

    def _pid_terms(self, w: float, r: float
                   ) -> tuple[float, float, float, float, float, float]:
        """The speed PID's terms for measured speed ``w`` and reference ``r`` (rad/s):
        (error, proportional, integral increment, integral, derivative, acceleration
        feedback), torques in N·m. The image's terms live in fixed ranges (speeds within
        ±speed_fs, torque terms within ±torque_fs) and saturate there; the reference models
        the same narrowing points."""
        p = self.p
        fs_w, fs_t = p.speed_fs_rad_s, p.torque_fs_nm
        e = min(max(r - w, -fs_w), fs_w)
        u_p = min(max(p.kp * e, -fs_t), fs_t)
        alpha = self.alpha_i(abs(e)) if self.flags & FeatureFlag.VARIABLE_INTEGRAL else 1.0
        ki = 0.0 if self.observer else p.ki  # the observer's estimate is the integral action
        inc = ki * self.period * alpha * e
        integ = min(max(self.integ + inc, -self.i_limit), self.i_limit)
        de = min(max(e - self.e_prev, -fs_w), fs_w)
        v = min(max(p.derivative_gain / self.period * de, -fs_t), fs_t)
        if self.flags & FeatureFlag.INCOMPLETE_DERIVATIVE:
            u_d = self.alpha_d * self.u_d + (1.0 - self.alpha_d) * v
        else:
            u_d = v
        u_g = 0.0
        if self.flags & FeatureFlag.ACCEL_FEEDBACK and self.primed:
            dw = min(max(w - self.w_prev, -fs_w), fs_w)
            tg = min(max(p.tau_g * dw / self.period, -fs_t), fs_t)
            if abs(tg) >= p.a_g and abs(w) <= p.omega_g:
                u_g = tg - math.copysign(p.a_g, tg)
        return e, u_p, inc, integ, u_d, u_g

    def _feedforward_step(self, ff_ref: float, base_rate: float, u_pid: float) -> float:
        """The friction feed-forward (N·m) for the feed-forward's reference ``ff_ref``
        (rad/s), the base rate and this tick's PID command (which sets t_yh at a reversal):
        the Dahl pre-sliding law, or the static zone then eq 7's dynamic friction."""
        p = self.p
        direct = self.flags & FeatureFlag.BASE_DIRECT and self.flags & FeatureFlag.BASE_RELATIVE
        if self.flags & FeatureFlag.BASE_RELATIVE and not direct:
            ff_ref -= base_rate  # rad/s, as the image (BASE_RELATIVE)
        slim = p.speed_limit_rad_s
        ff_ref = min(max(ff_ref, -slim), slim)
        self.r_est += self.gq_beta * (ff_ref - self.r_est)
        w_ff = min(max(self.r_est - base_rate, -slim), slim) if direct else self.r_est
        moving = ff_ref != 0.0 or (direct and base_rate != 0.0)
        sign = ((w_ff > 0) - (w_ff < 0)) if moving else 0
        ff = 0.0
        if self.flags & FeatureFlag.FEEDFORWARD and self.flags & FeatureFlag.PRESLIDING:
            if w_ff:
                model = self.cw if w_ff > 0 else self.ccw
                stiffness = (p.presliding_stiffness_cw if w_ff > 0
                             else p.presliding_stiffness_ccw)
                self.ps = dahl_step(self.ps, w_ff * self.period,
                                    stribeck_magnitude(model.friction, abs(w_ff)), stiffness,
                                    p.dahl_exponent)
            ff = self.ps
            self.static_active = False
        elif sign and self.flags & FeatureFlag.FEEDFORWARD:
            ff = self._static_then_dynamic(sign, w_ff, u_pid)
        else:
            self.static_active = False
        self.ref_sign = sign
        return ff

    def _static_then_dynamic(self, sign: int, w_ff: float, u_pid: float) -> float:
        """Eq 11's static zone for t_yh after a reversal (STATIC_ZONE), then eq 7 (N·m)."""
        ff = 0.0
        if sign != self.ref_sign and self.flags & FeatureFlag.STATIC_ZONE:
            self.static_active = True
            self.static_ticks = 0
            self.t_yh = self.transition_time(abs(u_pid))
        if self.static_active:
            t = self.static_ticks * self.period
            if t > self.t_yh:
                self.static_active = False
            else:
                self.static_ticks += 1
                ff = self.feedforward(sign, self.r_est, t, self.t_yh)
        if not self.static_active:
            ff = self.feedforward(sign, w_ff, None, 0.0)
        return ff
