"""Physics of one stabilised-platform axis: the emulator's truth, independent of the controller.

Model (inertial frame, SI units):

* Torque motor: the command is quantised and limited, then a first-order current-loop lag.
* Shaft (motor-side inertia ``J_m``) carries the bearing friction, which acts on the speed
  *relative to the base*. An elasto-plastic bristle state ``z`` (Dupont et al. 2002; LuGre when
  ``elastic_fraction`` = 0) gives pre-sliding without LuGre's drift under held loads:
  ``dz/dt = v·(1 - alpha(z, v)·sigma0·z·sgn(v)/g(v))`` and
  ``F = sigma0·z + sigma1·(1 - alpha·(1 - e^{-(v/w_s)^2}))·dz/dt + m_v·v``: the bristle damping
  is whole while the bristle is elastic and fades as in LuGre once it slides.
  Here ``g(v) = f_k + (f_max - f_k)·e^{-(v/w_s)^2}`` per direction, scaled by drift and ripple.
  Its steady state is exactly the Stribeck curve of the configured truth.
* Frictional memory (optional, ``[memory]``): the Stribeck excess is evaluated not at the
  instantaneous speed but through a contact-age state ``a`` (s) following the rate-and-state
  aging law ``da/dt = 1 - |v|·a/L``, with the slip distance ``L`` of the direction of motion:
  ``g = f_k + (f_max - f_k)·e^{-(L/(a·w_s))^2}``. At steady sliding ``a = L/|v|``, so the steady
  state is still eq 7 exactly; after a speed change the excess relaxes over about ``L`` of
  travel (seals and greased contacts lag); at rest the contact ages (``a`` grows, up to a
  saturation) back to f_max. The shaft starts fully aged (breakaway from a long rest is
  f_max).
* Payload (inertia ``J_l``, where the gyro sits) hangs on the shaft through one lightly damped
  structural mode. With ``resonance_hz = 0`` the axis is one rigid body.
* Base motion (none, sine, or a time series) moves the bearing's outer race.

Integration: fixed sub-steps inside the control period. Over one sub-step the relative speed is
held, and the bristle state is advanced by the *exact* solution of its linear ODE
(``z_ss + (z - z_ss)·e^{-a·h}``), which is stable at any speed; so is the contact age
(``L/|v| + (a - L/|v|)·e^{-x}``, ``x = |v|·h/L``). The masses use symplectic
Euler, stable because the config refuses sub-steps above the stiffest mode's limit
(:func:`firmware_sim.platform.config.stability_limit_problems`). The motor lag and the gyro
filter use exact exponential factors. Everything is deterministic for a given seed.
"""

from __future__ import annotations

import bisect
import math
import random
from collections import deque
from collections.abc import Callable

from firmware_sim.platform.config import PlatformConfig

TWO_PI = 2.0 * math.pi
AGE_SATURATION = 30.0
"""A contact stops ageing at AGE_SATURATION·L/w_s, the larger of the two directions': its memory
speed is then at most w_s/30, where the Stribeck excess is 99.9 % whole, so breakaway after a
long rest is f_max either way. Ageing without bound
would make a shaft that rested for a year forget it over ln(year·v/L) slip distances, where
a real contact's excess has long saturated."""


class BaseMotion:
    """Angle and rate of the base (vehicle) about the axis, as functions of time."""

    def __init__(self, cfg: PlatformConfig) -> None:
        b = cfg.base
        self.kind = b.motion
        self.amplitude = math.radians(b.amplitude_deg)
        self.omega = TWO_PI * b.frequency_hz
        self.times = [t for t, _ in b.samples]
        self.angles = [a for _, a in b.samples]

    def angle(self, t: float) -> float:
        """Base angle at time t (rad)."""
        if self.kind == "sine":
            return self.amplitude * math.sin(self.omega * t)
        if self.kind == "file":
            i = bisect.bisect_right(self.times, t) - 1
            if i < 0:
                return self.angles[0]
            if i >= len(self.times) - 1:
                return self.angles[-1]
            t0, t1 = self.times[i], self.times[i + 1]
            a0, a1 = self.angles[i], self.angles[i + 1]
            return a0 + (a1 - a0) * (t - t0) / (t1 - t0)
        return 0.0

    def rate(self, t: float) -> float:
        """Base rate at time t (rad/s)."""
        if self.kind == "sine":
            return self.amplitude * self.omega * math.cos(self.omega * t)
        if self.kind == "file":
            i = bisect.bisect_right(self.times, t) - 1
            if i < 0 or i >= len(self.times) - 1:
                return 0.0
            return (self.angles[i + 1] - self.angles[i]) / (self.times[i + 1] - self.times[i])
        return 0.0

    @property
    def still(self) -> bool:
        return self.kind == "none"


class AxisPlant:
    """The emulated axis. Drive it with :meth:`set_torque_command` and :meth:`advance`; read it
    with :meth:`sample_gyro`, :meth:`encoder_counts` and the true-state attributes."""

    def __init__(self, cfg: PlatformConfig, period_s: float) -> None:
        self.cfg = cfg
        self.period_s = period_s
        self.h_max = period_s / cfg.axis.sub_steps
        a, m, p = cfg.axis, cfg.motor, cfg.presliding
        self.rigid = a.resonance_hz <= 0.0
        self.j_m = a.motor_inertia_kg_m2 + (a.load_inertia_kg_m2 if self.rigid else 0.0)
        self.j_l = a.load_inertia_kg_m2
        if self.rigid:
            self.k_s = self.c_s = 0.0
        else:
            j_eff = a.motor_inertia_kg_m2 * a.load_inertia_kg_m2 / (
                a.motor_inertia_kg_m2 + a.load_inertia_kg_m2)
            w_r = TWO_PI * a.resonance_hz
            self.k_s = w_r * w_r * j_eff
            self.c_s = 2.0 * a.resonance_damping * math.sqrt(self.k_s * j_eff)
        self.sigma0 = p.stiffness_nm_per_rad
        self.sigma1 = p.damping_nms_per_rad
        self.elastic_fraction = p.elastic_fraction
        f = cfg.friction
        # (f_k, f_max - f_k, omega_s, m_v) per direction, drift applied: N·m, rad/s, N·m·s/rad
        self.friction_cw = (f.cw.f_k * f.drift, (f.cw.f_max - f.cw.f_k) * f.drift,
                            f.cw.omega_s, f.cw.m_v * f.drift)
        self.friction_ccw = (f.ccw.f_k * f.drift, (f.ccw.f_max - f.ccw.f_k) * f.drift,
                             f.ccw.omega_s, f.ccw.m_v * f.drift)
        mem = cfg.memory
        self.memory = mem.enabled
        self.slip_cw, self.slip_ccw = mem.slip_distance_cw_rad, mem.slip_distance_ccw_rad
        # One saturation for the contact, not one per direction: a shaft at rest has no
        # direction, and each direction's excess is whole at the larger of the two ages.
        self.age_cap_s = AGE_SATURATION * max(
            (slip / w_s for slip, w_s in ((self.slip_cw, f.cw.omega_s),
                                          (self.slip_ccw, f.ccw.omega_s)) if slip > 0.0),
            default=0.0)
        self.ripple = f.ripple_fraction
        self.ripple_n = f.ripple_cycles_per_rev
        self.peak = m.peak_torque_nm
        self.torque_lsb = m.torque_resolution_nm
        self.tau_motor = 1.0 / (TWO_PI * m.current_bandwidth_hz)
        self.tau_gyro = 1.0 / (TWO_PI * cfg.gyro.bandwidth_hz)
        self.base = BaseMotion(cfg)
        self.rng = random.Random(cfg.seed)
        self.gyro_noise = cfg.gyro.noise_rms_rad_s
        self.gyro_bias = cfg.gyro.bias_rad_s
        self.gyro_lsb = cfg.gyro.lsb_rad_s
        self.gyro_delay = cfg.gyro.delay_samples
        self.counts_per_rev = cfg.encoder.counts_per_rev
        self._factors: dict[float, tuple[int, float, float, float]] = {}
        self.friction_step = self._friction_element()
        self.oracle = False
        """Add the previous period's friction to every torque command (:meth:`end_period`)."""
        self.reset()

    def reset(self) -> None:
        """Axis aligned with the base and at rest in inertial space (as if already stabilised
        when the base starts moving), bristles relaxed, motor off.

        Starting it at the base's rate instead would have the loop brake 1.1 rad/s in the
        first milliseconds, and the gyro's bandwidth lag would leave the integrated gyro angle
        tau·w0 (about 360 arcsec) away from the truth for the rest of the run.
        """
        self.t = 0.0
        self.theta_m = self.theta_l = self.base.angle(0.0)
        self.w_m = self.w_l = 0.0
        self.z = 0.0
        self.age_s = math.inf  # a long rest: the first sub-step clamps it to age_cap_s
        self.torque_nm = 0.0
        self.torque_cmd_nm = 0.0
        self.gyro_state = 0.0
        self.gyro_fifo: deque[float] = deque([self.gyro_bias] * self.gyro_delay)
        self.friction_nm = 0.0
        self.friction_impulse_nms = 0.0
        self._period_mark = (0.0, 0.0)
        self.period_friction_nm = 0.0

    # -- test rig: the oracle compensation ---------------------------------------------------
    def end_period(self) -> None:
        """Mark a control period's sampling instant: :attr:`period_friction_nm` becomes the
        mean friction torque (N·m) since the previous mark, what :attr:`oracle` feeds back."""
        t0, impulse0 = self._period_mark
        if self.t > t0:
            self.period_friction_nm = (self.friction_impulse_nms - impulse0) / (self.t - t0)
        self._period_mark = (self.t, self.friction_impulse_nms)

    # -- actuation -------------------------------------------------------------------------
    def set_torque_command(self, torque_nm: float) -> None:
        """New amplifier command (held until the next call): quantised, then limited.

        With :attr:`oracle` set (the emulator's diagnostic, never a controller) the plant's own
        friction of the previous control period is added first: the bound for any friction
        compensation."""
        if self.oracle:
            torque_nm += self.period_friction_nm
        if self.torque_lsb > 0.0:
            torque_nm = math.floor(torque_nm / self.torque_lsb + 0.5) * self.torque_lsb
        self.torque_cmd_nm = min(max(torque_nm, -self.peak), self.peak)

    def _coefficients(self, duration: float) -> tuple[int, float, float, float]:
        cached = self._factors.get(duration)
        if cached is None:
            n = max(1, math.ceil(duration / self.h_max - 1e-9))
            h = duration / n
            cached = (n, h, -math.expm1(-h / self.tau_motor), -math.expm1(-h / self.tau_gyro))
            if len(self._factors) < 256:  # bus timing makes a few recurring durations
                self._factors[duration] = cached
        return cached

    def advance_to(self, t_s: float) -> None:
        """Integrate up to absolute time ``t_s`` (no-op if already there)."""
        self.advance(t_s - self.t)

    def advance(self, duration_s: float) -> None:
        """Integrate the axis over ``duration_s`` with the current torque command held."""
        if duration_s <= 0.0:
            return
        n, h, motor_a, gyro_a = self._coefficients(duration_s)
        base = self.base
        still = base.still
        sine = base.kind == "sine"
        amp_w, w_base = base.amplitude * base.omega, base.omega
        friction_step = self.friction_step
        rigid = self.rigid
        j_m, j_l, k_s, c_s = self.j_m, self.j_l, self.k_s, self.c_s
        t, z, age = self.t, self.z, self.age_s
        th_m, w_m, th_l, w_l = self.theta_m, self.w_m, self.theta_l, self.w_l
        tq, tq_cmd, gy = self.torque_nm, self.torque_cmd_nm, self.gyro_state
        f_total = 0.0
        impulse = self.friction_impulse_nms
        for _ in range(n):
            tm = t + 0.5 * h
            if still:
                wb = 0.0
            elif sine:
                wb = amp_w * math.cos(w_base * tm)
            else:
                wb = base.rate(tm)
            z, age, f_total = friction_step(w_m - wb, z, age, h, th_m, tm)
            impulse += f_total * h
            if rigid:
                w_m += h * (tq - f_total) / j_m
                th_m += h * w_m
                w_l, th_l = w_m, th_m
            else:
                ts = k_s * (th_m - th_l) + c_s * (w_m - w_l)
                w_m += h * (tq - f_total - ts) / j_m
                w_l += h * ts / j_l
                th_m += h * w_m
                th_l += h * w_l
            tq += (tq_cmd - tq) * motor_a
            gy += (w_l - gy) * gyro_a
            t += h
        self.t, self.z, self.age_s = t, z, age
        self.theta_m, self.w_m, self.theta_l, self.w_l = th_m, w_m, th_l, w_l
        self.torque_nm, self.gyro_state = tq, gy
        self.friction_nm = f_total
        self.friction_impulse_nms = impulse

    def _friction_element(self) -> Callable[[float, float, float, float, float, float],
                                            tuple[float, float, float]]:
        """The friction element as a function with this plant's constants bound once: it runs
        at every sub-step, where looking each constant up on the plant costs more than its
        arithmetic. Built by ``__init__`` as :attr:`friction_step`."""
        cw = (*self.friction_cw, self.slip_cw)
        ccw = (*self.friction_ccw, self.slip_ccw)
        memory, age_cap = self.memory, self.age_cap_s
        ripple, ripple_n, base_angle = self.ripple, self.ripple_n, self.base.angle
        s0, s1 = self.sigma0, self.sigma1
        bristle = _bristle_law(s0, self.elastic_fraction)
        exp, sin = math.exp, math.sin

        def friction_step(v: float, z: float, age: float, h: float, theta_m: float,
                          t: float) -> tuple[float, float, float]:
            """One sub-step of the friction element at relative speed ``v`` held for ``h``
            seconds: returns (new bristle state, new contact age in s, friction torque in
            N·m). The only friction code."""
            f_k, d_f, w_s, m_v, slip = cw if v >= 0.0 else ccw
            x = v / w_s
            ex = exp(-x * x)
            if memory:
                speed = -v if v < 0.0 else v
                if slip <= 0.0:
                    g = f_k + d_f * ex  # no memory this way; the contact's age is left as it is
                else:
                    decay = speed * h / slip
                    if decay < 1e-12:
                        age += h  # at rest (or as good as): the contact ages
                    else:
                        steady_age = slip / speed
                        age = steady_age + (age - steady_age) * exp(-decay)
                    if age > age_cap:
                        age = age_cap
                    m = slip / (age * w_s) if age > 0.0 else math.inf
                    g = f_k + d_f * exp(-m * m)
            else:
                g = f_k + d_f * ex
            if ripple:
                g *= 1.0 + ripple * sin(ripple_n * (theta_m - base_angle(t)))
            if g <= 0.0:
                # no Coulomb or Stribeck part left (f_k = 0 beyond the Stribeck region): no
                # bristle
                return 0.0, age, m_v * v
            z_new, damping = bristle(v, z, g, h, ex) if v != 0.0 else (z, ex)
            return z_new, age, s0 * z_new + s1 * damping * (z_new - z) / h + m_v * v

        return friction_step

    def steady_friction_at(self, speed_rad_s: float, settle_s: float) -> float:
        """Friction torque (N·m) after sliding at a constant relative speed for ``settle_s``,
        through the plant's own friction element (the shaft speed is imposed). The contact age
        has an exact update at a held speed, and so has the bristle once it slides (alpha 1),
        so long settles take longer steps (at most 20 000 of them, never shorter than the
        plant's sub-step)."""
        steps = max(1, min(math.ceil(settle_s / self.h_max), 20_000))
        h = settle_s / steps
        z, age, f, t = 0.0, math.inf, 0.0, 0.0
        theta = 0.0
        for _ in range(steps):
            z, age, f = self.friction_step(speed_rad_s, z, age, h, theta, t)
            theta += speed_rad_s * h
            t += h
        return f

    # -- sensing ---------------------------------------------------------------------------
    def sample_gyro(self) -> float:
        """Gyro output now (rad/s): filtered inertial payload rate, bias, noise, quantum, delay."""
        value = self.gyro_state + self.gyro_bias
        if self.gyro_noise:
            value += self.rng.gauss(0.0, self.gyro_noise)
        if self.gyro_lsb:
            value = math.floor(value / self.gyro_lsb + 0.5) * self.gyro_lsb
        if self.gyro_fifo:
            self.gyro_fifo.append(value)
            value = self.gyro_fifo.popleft()
        return value

    def relative_angle(self) -> float:
        """Shaft angle relative to the base (rad)."""
        return self.theta_m - self.base.angle(self.t)

    def encoder_counts(self) -> int:
        """Relative-angle encoder reading (counts, unwrapped)."""
        return math.floor(self.relative_angle() / TWO_PI * self.counts_per_rev)

    @property
    def inertial_angle(self) -> float:
        """True inertial angle of the payload (rad): what stabilisation is judged on."""
        return self.theta_l

    @property
    def relative_speed(self) -> float:
        """Shaft speed relative to the base (rad/s)."""
        return self.w_m - self.base.rate(self.t)

    def energy_j(self) -> float:
        """Kinetic + elastic energy relative to a still base (J), for passivity checks."""
        e = 0.5 * self.j_m * self.w_m ** 2 + 0.5 * self.sigma0 * self.z ** 2
        if not self.rigid:
            twist = self.theta_m - self.theta_l
            e += 0.5 * self.j_l * self.w_l ** 2 + 0.5 * self.k_s * twist ** 2
        return e


def _bristle_law(s0: float, elastic: float
                 ) -> Callable[[float, float, float, float, float], tuple[float, float]]:
    """The elasto-plastic bristle's sub-step with its stiffness ``s0`` (N·m/rad) and elastic
    fraction bound: ``bristle(v, z, g, h, ex) -> (z_new, damping)`` at relative speed ``v``
    != 0 (rad/s) over ``h`` s, from deflection ``z`` (rad), with friction level ``g`` (N·m)
    and ``ex`` = exp(-(v/w_s)^2); ``damping`` is the share of sigma_1 that acts."""
    exp, expm1, sin, pi = math.exp, math.expm1, math.sin, math.pi

    def bristle(v: float, z: float, g: float, h: float, ex: float) -> tuple[float, float]:
        z_max = g / s0
        # alpha(z, v) of the elasto-plastic model (Dupont et al. 2002): 0 while the bristle
        # is unloading or within its elastic deflection z_ba, 1 at the steady deflection
        # z_max, a smooth sine blend between. With elastic_fraction 0 it is LuGre (alpha 1).
        if elastic <= 0.0:
            alpha = 1.0
        elif (z > 0.0) != (v > 0.0) or z == 0.0:
            alpha = 0.0
        else:
            z_abs = abs(z)
            z_ba = elastic * z_max
            if z_abs <= z_ba:
                alpha = 0.0
            elif z_abs >= z_max:
                alpha = 1.0
            else:
                alpha = 0.5 * sin(pi * (z_abs - 0.5 * (z_max + z_ba)) / (z_max - z_ba)) + 0.5
        # full sigma_1 while the bristle is elastic (Dupont's model), LuGre's
        # sigma_1·exp(-(v/w_s)^2) as sliding takes over: a stuck axis never rings undamped
        damping = 1.0 - alpha * (1.0 - ex)
        if alpha >= 1.0:
            # dz/dt = v - a z with a constant over the sub-step: exact exponential solution
            z_ss = z_max if v > 0.0 else -z_max
            ah = s0 * abs(v) * h / g
            return (z_ss if ah > 40.0 else z_ss + (z - z_ss) * exp(-ah)), damping
        a = alpha * s0 * abs(v) / g
        ah = a * h
        phi = 1.0 if ah < 1e-12 else -expm1(-ah) / ah  # (1 - e^-ah)/ah
        z_new = z + (v - a * z) * h * phi
        # a loading bristle never passes its steady deflection within one sub-step
        if v > 0.0 and z_new > z_max:
            z_new = max(z, z_max)
        elif v < 0.0 and z_new < -z_max:
            z_new = min(z, -z_max)
        return z_new, damping

    return bristle
