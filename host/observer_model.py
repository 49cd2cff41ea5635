"""The friction observer's float design: the axis's discrete model, its steady-state Kalman
gain, and their quantisation into the image's observer section (the tick:
``firmware_sim.controller.FcpidController``, its ``_observer_*`` methods).

The model, in the tick's normalised units (speeds as fractions of full-scale speed, torques of
full-scale torque, the friction's rate per tick), is the rigid axis J·dw/dt = u - f driven by
the command u less the look-up feed-forward, with f the friction that look-up leaves; the gyro
g a first-order lag of w at its bandwidth, then ``gyro_delay_samples`` samples of delay; f a
ramp (f' = r, r a random walk: the Kalman gain's process noise). Two discretisations:

* ``forward``: Euler steps of one period (w(n+1) = w + k·(u - f), g(n+1) = λ·g + (1-λ)·w(n)):
  the command acts at once and the gyro sees the speed of the period's start;
* ``zoh``: the exact discretisation of the same axis with the current loop's lag, the
  previous command held for the actuation delay and the new one for the rest of the period.

States: [w, g, (m: motor torque, zoh with a motor lag), f, r, gyro delay line...]; the gyro
measures g (or the last delay state). Measurement noise: the gyro's rms noise per sample.
Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.params import ControllerParams, ObserverParams, ParamsError
from protocol.image import (
    KD_SHARE_ONE_Q15,
    OBSERVER_MAX_STATES,
    ObserverCoefficients,
    ObserverDesign,
)
from protocol.scaling import GAIN_FRAC_BITS, INT32_MAX, Q31_FRAC_BITS, Scalings

SPEED_STATE_PROCESS_NOISE = 1e-12
"""rad²/s² per period on the speed state: only so the Riccati recursion stays well posed (the
speed's model is exact but for the friction)."""
RICCATI_ITERATIONS = 20_000


@dataclass(frozen=True)
class ObserverModel:
    """The observer's discrete model in the tick's normalised units."""

    names: tuple[str, ...]
    phi: np.ndarray
    """State transition, one period."""
    gamma_prev: np.ndarray
    """Effect of the previous period's model input (held during the actuation delay)."""
    gamma_new: np.ndarray
    """Effect of this period's model input."""
    measured: int
    disturbance: int
    start_mask: int
    """Bit i: state i starts at the gyro's reading (the speeds)."""

    @property
    def c(self) -> np.ndarray:
        row = np.zeros(len(self.names))
        row[self.measured] = 1.0
        return row


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential (scaling and squaring of a Taylor series): the model's matrices are
    small and well scaled."""
    norm = float(np.linalg.norm(a, 1))
    squarings = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    scaled = a / 2.0 ** squarings
    result = np.eye(len(a))
    term = np.eye(len(a))
    for k in range(1, 24):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def _zoh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(exp(a·h), ∫exp(a·s)ds·b over [0, h]): a held input over ``h`` seconds."""
    n = len(a)
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n] = a
    augmented[:n, n] = b
    e = _expm(augmented * h)
    return e[:n, :n], e[:n, n]


def observer_model(o: ObserverParams, scalings: Scalings,
                   max_states: int | None = OBSERVER_MAX_STATES,
                   stiffness_nm_per_rad: float = 0.0) -> ObserverModel:
    """The discrete model of :class:`ObserverParams` at the image's scalings; ParamsError if
    it has more than ``max_states`` states (None: any number, for a model that only the
    loop analysis uses, never the image). ``stiffness_nm_per_rad`` > 0 (``zoh`` only, for
    the loop analysis): the axis stuck in its pre-sliding spring, ``f`` the bristle's force
    (f' = stiffness·w, undamped: the bristle's damping is not identified) instead of a
    ramp."""
    if stiffness_nm_per_rad > 0.0 and o.model != "zoh":
        raise ValueError("a stuck axis is modelled with the zoh discretisation only")
    t = scalings.period_s
    k_w = scalings.torque_fs_nm / (o.inertia_kg_m2 * scalings.speed_fs_rad_s)  # 1/s
    tau_g = 1.0 / (2.0 * math.pi * o.gyro_bandwidth_hz)
    motor = o.model == "zoh" and o.motor_bandwidth_hz > 0.0
    names = ["w", "g", *(["m"] if motor else []), "f", "r"]
    i = {name: index for index, name in enumerate(names)}
    n = len(names)
    if o.model == "forward":
        phi, gamma_prev, gamma_new = _forward_model(i, k_w, t, tau_g)
    else:
        phi, gamma_prev, gamma_new = _zoh_model(o, scalings, i, k_w, tau_g, motor,
                                                stiffness_nm_per_rad)
    delay = o.gyro_delay_samples
    total = n + delay
    if max_states is not None and total > max_states:
        raise ParamsError(f"observer.gyro_delay_samples: {delay} samples of delay make "
                          f"{total} states with the {o.model} model; the image holds "
                          f"{max_states}")
    big = np.zeros((total, total))
    big[:n, :n] = phi
    for d in range(delay):
        big[n + d, i["g"] if d == 0 else n + d - 1] = 1.0
    pad = np.zeros(delay)
    names += [f"y{d + 1}" for d in range(delay)]
    speeds = {"w", "g", *(f"y{d + 1}" for d in range(delay))}
    return ObserverModel(
        names=tuple(names), phi=big, gamma_prev=np.concatenate([gamma_prev, pad]),
        gamma_new=np.concatenate([gamma_new, pad]),
        measured=total - 1 if delay else i["g"], disturbance=i["f"],
        start_mask=sum(1 << index for index, name in enumerate(names) if name in speeds))


Discrete = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(phi, gamma_prev, gamma_new) of a discrete model without its gyro delay."""


def _forward_model(i: dict[str, int], k_w: float, t: float, tau_g: float) -> Discrete:
    """The forward-Euler model: the friction torque ``f`` a ramp, the speed integrating the
    command less ``f`` (``k_w`` 1/s: Q31 speed per Q31 torque per second), the gyro a
    one-pole lag ``tau_g`` (s), period ``t`` (s)."""
    n = len(i)
    lag = math.exp(-t / tau_g)
    phi = np.eye(n)
    phi[i["w"], i["f"]] = -k_w * t
    phi[i["g"], i["w"]], phi[i["g"], i["g"]] = 1.0 - lag, lag
    phi[i["f"], i["r"]] = 1.0
    gamma_prev = np.zeros(n)
    gamma_new = np.zeros(n)
    gamma_new[i["w"]] = k_w * t
    return phi, gamma_prev, gamma_new


def _zoh_model(o: ObserverParams, scalings: Scalings, i: dict[str, int], k_w: float,
               tau_g: float, motor: bool, stiffness_nm_per_rad: float) -> Discrete:
    """The exact zero-order-hold model with the actuation delay (the command held
    ``o.actuation_delay_s`` into the period), the motor's lag where ``motor``, and ``f``
    a ramp or (``stiffness_nm_per_rad`` > 0) the pre-sliding spring."""
    n = len(i)
    t = scalings.period_s
    a = np.zeros((n, n))
    b = np.zeros(n)
    if motor:
        tau_m = 1.0 / (2.0 * math.pi * o.motor_bandwidth_hz)
        a[i["w"], i["m"]] = k_w
        a[i["m"], i["m"]], b[i["m"]] = -1.0 / tau_m, 1.0 / tau_m
    else:
        b[i["w"]] = k_w
    a[i["w"], i["f"]] = -k_w
    a[i["g"], i["w"]], a[i["g"], i["g"]] = 1.0 / tau_g, -1.0 / tau_g
    if stiffness_nm_per_rad > 0.0:
        # the bristle's force (Q31 of torque_fs) grows as the shaft (speed_fs units) moves
        a[i["f"], i["w"]] = stiffness_nm_per_rad * scalings.speed_fs_rad_s \
            / scalings.torque_fs_nm
    else:
        a[i["f"], i["r"]] = 1.0 / t  # r: the friction's change per period
    held_phi, held_gamma = _zoh(a, b, o.actuation_delay_s)
    new_phi, new_gamma = _zoh(a, b, t - o.actuation_delay_s)
    return new_phi @ held_phi, new_phi @ held_gamma, new_gamma


def kalman_gain(model: ObserverModel, o: ObserverParams, scalings: Scalings) -> np.ndarray:
    """Steady-state Kalman gain (predicted-state form, applied as x += L·(y - x_measured))
    for process noise on the speed (tiny) and on the friction's rate, and the gyro's noise."""
    t = scalings.period_s
    n = len(model.names)
    q = np.zeros(n)
    q[model.names.index("w")] = SPEED_STATE_PROCESS_NOISE / scalings.speed_fs_rad_s ** 2
    # r is the change per period of f/torque_fs: a rate (N·m/s) times T/torque_fs, whose
    # random walk over one period has variance q·T
    q[model.names.index("r")] = o.process_noise * t * (t / scalings.torque_fs_nm) ** 2
    r = (o.gyro_noise_rad_s / scalings.speed_fs_rad_s) ** 2
    phi, c = model.phi, model.c
    p = np.eye(n) * 1e-6
    for _ in range(RICCATI_ITERATIONS):
        predicted = phi @ p @ phi.T + np.diag(q)
        gain = predicted @ c / (c @ predicted @ c + r)
        updated = predicted - np.outer(gain, c @ predicted)
        converged = np.allclose(updated, p, rtol=1e-12, atol=1e-24)
        p = updated
        if converged:
            break
    predicted = phi @ p @ phi.T + np.diag(q)
    return predicted @ c / (c @ predicted @ c + r)


def kalman_gains(model: ObserverModel, o: ObserverParams, scalings: Scalings
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The moving and the rest gain: the Kalman gain for ``o.process_noise`` and for it times
    ``o.rest_noise_ratio`` (the axis held at rest)."""
    rest = ObserverParams(**{**vars(o), "process_noise": o.process_noise * o.rest_noise_ratio})
    return kalman_gain(model, o, scalings), kalman_gain(model, rest, scalings)


def estimate_bound_nm(params: ControllerParams) -> float:
    """The estimate's clamp: (1 + margin) times the largest eq 7 friction of either direction
    from standstill to the speed limit (f_max, or the viscous branch at the limit)."""
    largest = max(max(f.f_max, f.f_k + f.m_v * params.speed_limit_rad_s)
                  for f in (params.cw, params.ccw))
    return (1.0 + params.observer.bound_margin) * largest


def _q23(value: float, name: str) -> int:
    q = math.floor(value * (1 << GAIN_FRAC_BITS) + 0.5)
    if not -INT32_MAX <= q <= INT32_MAX:
        raise ParamsError(f"{name}: {value:g} does not fit the observer's Q8.23 coefficients")
    return q


def observer_coefficients(params: ControllerParams, scalings: Scalings
                          ) -> tuple[ObserverCoefficients, ObserverDesign]:
    """The image's observer section (and its design record) for ``params``."""
    o = params.observer
    model = observer_model(o, scalings)
    gain, rest_gain = kalman_gains(model, o, scalings)
    n, m = len(model.names), OBSERVER_MAX_STATES
    phi = [0] * (m * m)
    for row in range(n):
        for col in range(n):
            phi[row * m + col] = _q23(model.phi[row, col], f"observer phi[{row}][{col}]")

    def vector(values: np.ndarray, name: str) -> tuple[int, ...]:
        return tuple(_q23(v, f"observer {name}[{k}]") for k, v in enumerate(values)) \
            + (0,) * (m - n)

    bound_nm = estimate_bound_nm(params)
    bound = min(math.floor(bound_nm / scalings.torque_fs_nm * (1 << Q31_FRAC_BITS) + 0.5),
                INT32_MAX)
    coefficients = ObserverCoefficients(
        states=n, measured=model.measured, disturbance=model.disturbance,
        start_mask=model.start_mask, bound_q31=bound,
        kd_share_q15=math.floor(o.derivative_scale * KD_SHARE_ONE_Q15 + 0.5),
        phi_q23=tuple(phi),
        gamma_prev_q23=vector(model.gamma_prev, "gamma_prev"),
        gamma_new_q23=vector(model.gamma_new, "gamma_new"), gain_q23=vector(gain, "gain"),
        rest_gain_q23=vector(rest_gain, "rest_gain"))
    design = ObserverDesign(
        inertia_kg_m2=o.inertia_kg_m2, gyro_bandwidth_hz=o.gyro_bandwidth_hz,
        gyro_delay_samples=float(o.gyro_delay_samples), actuation_delay_s=o.actuation_delay_s,
        motor_bandwidth_hz=o.motor_bandwidth_hz, process_noise=o.process_noise,
        gyro_noise_rad_s=o.gyro_noise_rad_s, bound_nm=bound_nm)
    return coefficients, design

