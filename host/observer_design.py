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
from dataclasses import dataclass, replace

import numpy as np

from host.params import ControllerParams, ObserverParams, ParamsError
from protocol.image import (
    KD_SHARE_ONE_Q15,
    OBSERVER_MAX_STATES,
    FeatureFlag,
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
        lag = math.exp(-t / tau_g)
        phi = np.eye(n)
        phi[i["w"], i["f"]] = -k_w * t
        phi[i["g"], i["w"]], phi[i["g"], i["g"]] = 1.0 - lag, lag
        phi[i["f"], i["r"]] = 1.0
        gamma_prev = np.zeros(n)
        gamma_new = np.zeros(n)
        gamma_new[i["w"]] = k_w * t
    else:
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
        phi = new_phi @ held_phi
        gamma_prev, gamma_new = new_phi @ held_gamma, new_gamma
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


# -- the loop with the observer: stability margins and the rule for the process noise ------

INERTIA_ERROR = 0.3
"""The rule's robustness: the linear loop must stay stable with the model's inertia 30 % above
and 30 % below the axis's (the axis 1/1.3 and 1/0.7 times the model's)."""
PROCESS_NOISE_GRID = tuple(10.0 ** (e / 4) for e in range(8, 25))
"""Candidates for the rule, N²·m²/s³: 1e2 to 1e6 in quarter decades."""


@dataclass(frozen=True)
class LoopMargins:
    """The speed loop's margins, broken at the torque command (float design model)."""

    gain_margin_db: float
    phase_margin_deg: float
    crossover_hz: float
    stable: bool
    """The closed loop's eigenvalues are all inside the unit circle."""


def _linear_map(step, n_state: int, n_in: int) -> tuple[np.ndarray, ...]:
    """(A, B, C, D) of a linear one-period update ``step(state, inputs) -> (state, outputs)``,
    read off its response to unit vectors."""
    zero_x, zero_u = np.zeros(n_state), np.zeros(n_in)
    x0, y0 = step(zero_x, zero_u)
    a = np.column_stack([step(e, zero_u)[0] - x0 for e in np.eye(n_state)]) \
        if n_state else np.zeros((0, 0))
    c = np.column_stack([step(e, zero_u)[1] - y0 for e in np.eye(n_state)]) \
        if n_state else np.zeros((len(y0), 0))
    b = np.column_stack([step(zero_x, e)[0] - x0 for e in np.eye(n_in)])
    d = np.column_stack([step(zero_x, e)[1] - y0 for e in np.eye(n_in)])
    return a, b, c, d


@dataclass(frozen=True)
class OpenLoop:
    """The speed loop broken at the torque command, one period per step: x' = A·x + B·u_in
    + B_err·err, the controller's command u_c = C·x + D_err·err; it closes as u_in = u_c.
    ``err``: an error added to the controller's command where it is formed (it reaches the
    axis and the observer's model input), then one per observer state, added to its
    prediction: where the image's rounding enters."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    b_err: np.ndarray
    d_err: np.ndarray


def open_loop(params: ControllerParams, scalings: Scalings, observer: bool = True,
              process_noise: float | None = None, inertia_scale: float = 1.0,
              plant_model: str = "zoh", stiffness_nm_per_rad: float = 0.0) -> OpenLoop:
    """The speed loop broken at the torque command (:class:`OpenLoop`); the axis as
    ``plant_model`` has it, its inertia ``inertia_scale`` times the observer's model's;
    sliding, or (``stiffness_nm_per_rad`` > 0) stuck in its pre-sliding spring. The
    derivative gain is the image's: with the observer, times its ``derivative_scale``."""
    o = params.observer
    if process_noise is not None:
        o = ObserverParams(**{**vars(o), "process_noise": process_noise})
    t = scalings.period_s
    plant_params = ObserverParams(**{**vars(o), "model": plant_model,
                                     "inertia_kg_m2": o.inertia_kg_m2 * inertia_scale})
    plant = observer_model(plant_params, scalings, max_states=None,  # the axis, not the image
                           stiffness_nm_per_rad=stiffness_nm_per_rad)
    friction = ("r",) if stiffness_nm_per_rad > 0.0 else ("f", "r")  # a spring is the axis's
    keep = [k for k, name in enumerate(plant.names) if name not in friction]
    p_phi = plant.phi[np.ix_(keep, keep)]
    p_prev, p_new = plant.gamma_prev[keep], plant.gamma_new[keep]
    p_c = plant.c[keep]
    model = observer_model(o, scalings)
    gain = kalman_gain(model, o, scalings)
    g = scalings.speed_fs_rad_s / scalings.torque_fs_nm  # gains in normalised units
    kd = params.kd * (o.derivative_scale if observer else 1.0)
    kp, kd_t, ki_t = params.kp * g, kd / t * g, params.ki * t * g
    filtered = bool(params.features & FeatureFlag.INCOMPLETE_DERIVATIVE)
    beta = t / (params.t_f + t)
    n_obs = len(model.names) if observer else 0
    # controller state: [observer x..., its previous input] (with the observer), e_prev,
    # [u_d] (filtered derivative), [integral] (without the observer): only states that are
    # there, so no unused state sits on the unit circle
    n_c = (n_obs + 1 if observer else 0) + 1 + int(filtered) + int(not observer)

    def controller(state: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, command_error, state_errors = inputs[:1], inputs[1], inputs[2:]
        rest = list(state[n_obs + 1:] if observer else state)
        e_prev = rest.pop(0)
        u_d_prev = rest.pop(0) if filtered else 0.0
        integral = rest.pop(0) if not observer else 0.0
        e = -y[0]
        v = kd_t * (e - e_prev)
        u_d = u_d_prev + beta * (v - u_d_prev) if filtered else v
        estimate = 0.0
        nxt: list[float] = []
        if observer:
            x = state[:n_obs] + gain * (y[0] - state[model.measured])
            estimate = x[model.disturbance]
        else:
            integral = integral + ki_t * e
        u = kp * e + u_d + integral + estimate + command_error
        if observer:
            nxt += list(model.phi @ x + model.gamma_prev * state[n_obs] + model.gamma_new * u
                        + state_errors)
            nxt.append(u)
        nxt.append(e)
        if filtered:
            nxt.append(u_d)
        if not observer:
            nxt.append(integral)
        return np.array(nxt), np.array([u])

    a_c, b_c, c_c, d_c = _linear_map(controller, n_c, 2 + n_obs)
    n_p = len(keep)
    # open loop from the plant's input u_in to the controller's output; plant states plus
    # the held previous input
    a = np.zeros((n_p + 1 + n_c, n_p + 1 + n_c))
    b = np.zeros(n_p + 1 + n_c)
    a[:n_p, :n_p] = p_phi
    a[:n_p, n_p] = p_prev
    b[:n_p] = p_new
    b[n_p] = 1.0
    a[n_p + 1:, :n_p] = np.outer(b_c[:, 0], p_c)
    a[n_p + 1:, n_p + 1:] = a_c
    c = np.concatenate([d_c[0, 0] * p_c, [0.0], c_c[0]])
    b_err = np.zeros((len(a), 1 + n_obs))
    b_err[n_p + 1:] = b_c[:, 1:]
    return OpenLoop(a, b, c, b_err, d_c[0, 1:])


def command_error_gains(params: ControllerParams, scalings: Scalings,
                        plant_model: str = "forward", horizon: int = 20_000) -> np.ndarray:
    """How much of an error per tick reaches the command in the closed loop: the l1 norm
    (sum over ticks of the magnitude) of the impulse response from each error input of
    :class:`OpenLoop` (the command's, then each observer state's) to the command. An error
    bounded by e every tick moves the command by at most gain·e."""
    loop = open_loop(params, scalings, True, plant_model=plant_model)
    closed = loop.a + np.outer(loop.b, loop.c)
    inputs = loop.b_err + np.outer(loop.b, loop.d_err)
    gains = np.abs(loop.d_err).astype(float)
    state = inputs.copy()
    for _ in range(horizon):
        gains += np.abs(loop.c @ state)
        state = closed @ state
    return gains


def loop_response(params: ControllerParams, scalings: Scalings, freqs_hz: np.ndarray,
                  **options: object) -> np.ndarray:
    """The loop gain L(e^{j·2π·f·T}) (negative-feedback convention: the loop closes at
    L = -1) at each of ``freqs_hz``; ``options`` as :func:`open_loop`."""
    loop = open_loop(params, scalings, **options)
    a, b, c = loop.a, loop.b, loop.c
    t = scalings.period_s
    identity = np.eye(len(a))
    return np.array([-(c @ np.linalg.solve(np.exp(2j * math.pi * f * t) * identity - a, b))
                     for f in freqs_hz])


def loop_margins(params: ControllerParams, scalings: Scalings, observer: bool = True,
                 process_noise: float | None = None, inertia_scale: float = 1.0,
                 plant_model: str = "zoh") -> LoopMargins:
    """Margins of the speed loop (the image's PID, with or without the observer) on the
    axis as the ``zoh`` model has it (``plant_model``), its inertia ``inertia_scale`` times
    the observer's model's. Linear: no friction, no clamp, no saturation; the derivative as
    the image's INCOMPLETE_DERIVATIVE flag says; the PID's integral only without the
    observer. The gain margin is the smallest factor, up or down, that would close the loop
    at -1 (in dB, positive); the phase margin the smallest angle from -1 at a gain
    crossover."""
    options = {"observer": observer, "process_noise": process_noise,
               "inertia_scale": inertia_scale, "plant_model": plant_model}
    loop = open_loop(params, scalings, **options)
    t = scalings.period_s
    stable = _closes_stably(loop)
    freqs = np.geomspace(0.05, 0.5 / t * 0.999, 4000)
    loop = loop_response(params, scalings, freqs, **options)
    gm, pm, crossover = math.inf, math.inf, 0.0
    for k in range(len(freqs) - 1):
        l0, l1 = loop[k], loop[k + 1]
        if l0.imag * l1.imag <= 0.0 and l0.imag != l1.imag:
            # a crossing of the real axis: where on it (linear between the two samples)
            real = l0.real + (l1.real - l0.real) * l0.imag / (l0.imag - l1.imag)
            if real < 0.0:
                gm = min(gm, abs(20.0 * math.log10(-real)))
        if (abs(l0) - 1.0) * (abs(l1) - 1.0) <= 0.0:
            margin = abs(math.degrees(math.pi - abs(np.angle(l0))))
            if margin < pm:
                pm, crossover = margin, float(freqs[k])
    return LoopMargins(gm, pm, crossover, stable)


def _closes_stably(loop: OpenLoop) -> bool:
    """The loop :func:`open_loop` breaks, closed (u_in = C·x): every eigenvalue inside the
    unit circle."""
    return bool(np.max(np.abs(np.linalg.eigvals(loop.a + np.outer(loop.b, loop.c)))) < 1.0)


def loop_stable(params: ControllerParams, scalings: Scalings, observer: bool = True,
                process_noise: float | None = None, inertia_scale: float = 1.0,
                plant_model: str = "zoh") -> bool:
    """:attr:`LoopMargins.stable` of :func:`loop_margins` with the same arguments, without
    the frequency sweep of its margins (4000 frequencies: 20 times as long on the
    reference)."""
    return _closes_stably(open_loop(params, scalings, observer, process_noise, inertia_scale,
                                    plant_model))


ROBUSTNESS_STEPS = (INERTIA_ERROR, INERTIA_ERROR / 2, 0.0)
"""The inertia errors the rule asks the loop to survive, in the order it relaxes them."""
DERIVATIVE_SCALES = (1.0, 0.5, 0.25, 0.0)
"""Candidates for ``observer.derivative_scale``: the tuned kd, down to none."""
_EQUILIBRIUM_TOLERANCE = 1e-6
"""Stuck in its spring, the loop has one eigenvalue at exactly 1: any constant bristle force
with the estimate equal to it is an equilibrium (the estimate is the loop's integral). It is
neither growth nor decay, so the spectral radius leaves out eigenvalues this close to 1."""


def spectral_radius(params: ControllerParams, scalings: Scalings, process_noise: float,
                    inertia_scale: float = 1.0, stiffness_nm_per_rad: float = 0.0) -> float:
    """The largest closed-loop eigenvalue magnitude of the speed loop with the observer
    (:func:`open_loop` on the ``zoh`` axis, sliding or stuck in a spring of
    ``stiffness_nm_per_rad``): below 1 it is stable, and the smaller the faster its slowest
    mode decays (by that factor per period); infinite for a model beyond float range."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            loop = open_loop(params, scalings, True, process_noise, inertia_scale,
                             stiffness_nm_per_rad=stiffness_nm_per_rad)
            eigenvalues = np.linalg.eigvals(loop.a + np.outer(loop.b, loop.c))
    except (np.linalg.LinAlgError, ValueError, OverflowError):
        return math.inf  # a model beyond float range (a spring of 1e200 N·m/rad): not a loop
    if stiffness_nm_per_rad > 0.0:
        eigenvalues = eigenvalues[np.abs(eigenvalues - 1.0) > _EQUILIBRIUM_TOLERANCE]
    radius = float(np.max(np.abs(eigenvalues)))
    return radius if math.isfinite(radius) else math.inf


def step_overshoot(params: ControllerParams, scalings: Scalings, inertia_scale: float = 1.0,
                   ticks: int = 400) -> float:
    """Overshoot (a fraction of the step) of the gyro's speed after a unit step of the speed
    reference, in the linear loop of :func:`open_loop` with the observer (the axis sliding,
    its inertia ``inertia_scale`` times the model's) over ``ticks`` periods. The reference
    reaches the command as the PID's error does: kp times the step, and the derivative's kick
    (the observer's share of kd) on the first tick. Infinite when the loop diverges."""
    loop = open_loop(params, scalings, True, None, inertia_scale)
    closed = loop.a + np.outer(loop.b, loop.c)
    into = loop.b_err[:, 0] + loop.b * loop.d_err[0]  # an error at the command, as it forms
    g = scalings.speed_fs_rad_s / scalings.torque_fs_nm
    kp = params.kp * g
    kd_t = params.kd * params.observer.derivative_scale / scalings.period_s * g
    axis = observer_model(replace(params.observer, model="zoh", inertia_kg_m2=params.observer
                                  .inertia_kg_m2 * inertia_scale), scalings, max_states=None)
    gyro = axis.c[[k for k, name in enumerate(axis.names) if name not in ("f", "r")]]
    state = np.zeros(len(closed))
    peak = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for tick in range(ticks):
            speed = float(gyro @ state[:len(gyro)])
            if not math.isfinite(speed):
                return math.inf  # the loop is unstable: no overshoot to speak of
            peak = max(peak, speed)
            state = closed @ state + into * (kp + (kd_t if tick == 0 else 0.0))
    return peak - 1.0


def model_off_axis(params: ControllerParams, inertia_scale: float) -> ControllerParams:
    """``params`` with the observer's model inertia off the axis's: for the loop analysis
    with ``inertia_scale`` (the axis that many times the model), the axis stays as
    ``params`` has it and the model's inertia (and so its gain) moves."""
    return replace(params, observer=replace(
        params.observer, inertia_kg_m2=params.observer.inertia_kg_m2 / inertia_scale))


@dataclass(frozen=True)
class ObserverTuning:
    """What :func:`choose_observer_tuning` chose, and why it holds."""

    process_noise: float
    """N²·m²/s³, ``observer.process_noise``."""
    derivative_scale: float
    """``observer.derivative_scale``."""
    inertia_error: float
    """The inertia error (fraction, either way) the loop survives, sliding and stuck."""
    spectral_radius: float
    """The loop's spectral radius with the inertia exact, the worse of sliding and stuck."""
    step_overshoot: float
    """The linear loop's step overshoot (fraction) with the inertia exact, sliding."""


def choose_observer_tuning(params: ControllerParams, scalings: Scalings) -> ObserverTuning:
    """The rule for the observer's two knobs, the process noise and the share of kd it runs
    with, from the axis's figures alone (inertia, gyro lag and delay, actuation delay, motor
    lag, pre-sliding stiffness, the tuned gains), never from the experiments, for the loop
    of the ``fcpid-observer`` preset whatever ``params``' own features.

    The linear loop must stay stable both ways the axis runs: sliding (a free inertia) and
    stuck in its pre-sliding spring (each direction's identified stiffness, undamped),
    with the inertia exact and off by the error either way, both as the axis off the model
    (the gain designed for the identified inertia) and as the model off the axis (the gain
    designed for the wrong one, the knobs kept): at
    every reversal the axis spends tens of ms in the spring, and a loop stable only sliding
    limit-cycles there (a plant of docs/campaigns/plant_sample.toml with two samples of gyro
    delay did, at 120 Hz: the spring at 64 Hz and the delay). For the largest inertia error
    of :data:`ROBUSTNESS_STEPS` (the axis that much above and below the model's) at which
    some pair of :data:`DERIVATIVE_SCALES` and :data:`PROCESS_NOISE_GRID` is stable in every
    one of those loops, the pair whose step response overshoots least with the inertia exact
    (:func:`step_overshoot`: every reversal is a step of the speed reference), the smaller
    :func:`spectral_radius` on a tie. Values whose gain would not fit the image's Q8.23
    coefficients are never chosen. ParamsError when no pair is stable even with the
    inertia exact: the observer cannot run on this loop."""
    preset = params.with_features(FeatureFlag.fcpid_observer())  # the loop it will run in
    model = observer_model(params.observer, scalings)
    springs = sorted({params.presliding_stiffness_cw, params.presliding_stiffness_ccw})

    limit = INT32_MAX / (1 << GAIN_FRAC_BITS)  # the largest Q8.23 coefficient

    def fits(q: float) -> bool:
        """The value's gain fits the image's Q8.23 coefficients."""
        o = ObserverParams(**{**vars(params.observer), "process_noise": q})
        return bool(np.all(np.abs(np.concatenate(kalman_gains(model, o, scalings))) < limit))

    if not np.all(np.abs(np.concatenate([model.phi.ravel(), model.gamma_prev, model.gamma_new]))
                  < limit):
        raise ParamsError(f"the observer's model of a {params.observer.inertia_kg_m2:g} kg·m² "
                          "axis does not fit the image's Q8.23 coefficients")
    noises = [q for q in PROCESS_NOISE_GRID if fits(q)]
    if not noises:
        raise ParamsError("no observer process noise gives a gain that fits the image's Q8.23 "
                          "coefficients with this inertia and gyro")
    candidates = [(scale, q) for scale in DERIVATIVE_SCALES for q in noises]

    def with_pair(scale: float, q: float) -> ControllerParams:
        return replace(preset, observer=replace(preset.observer, derivative_scale=scale,
                                                process_noise=q))

    def radius(scale: float, q: float, inertia_scale: float, model_off: bool = False) -> float:
        p = with_pair(scale, q)
        if model_off:  # the axis as identified, the model's inertia off it
            p = model_off_axis(p, inertia_scale)
        return max(spectral_radius(p, scalings, q, inertia_scale, stiffness)
                   for stiffness in (0.0, *springs))

    def survives(pair: tuple[float, float], inertia_scale: float) -> bool:
        return all(radius(*pair, inertia_scale, off) < 1.0 for off in (False, True))

    nominal = {pair: radius(*pair, 1.0) for pair in candidates}
    overshoot: dict[tuple[float, float], float] = {}
    for error in ROBUSTNESS_STEPS:
        scales = (1.0 / (1.0 + error), 1.0 / (1.0 - error)) if error else ()
        stable = [pair for pair in candidates if nominal[pair] < 1.0
                  and all(survives(pair, k) for k in scales)]
        if stable:
            for pair in stable:
                if pair not in overshoot:
                    overshoot[pair] = step_overshoot(with_pair(*pair), scalings)
            scale, q = min(stable, key=lambda pair: (overshoot[pair], nominal[pair]))
            return ObserverTuning(q, scale, error, nominal[(scale, q)], overshoot[(scale, q)])
    raise ParamsError("no observer process noise and derivative keep the speed loop stable "
                      "sliding and stuck even with the inertia exact: the observer cannot "
                      "run with these gains and this gyro")


def with_observer_tuning(params: ControllerParams, scalings: Scalings
                         ) -> tuple[ControllerParams, str]:
    """``params`` with ``[observer]``'s process noise and derivative share as
    :func:`choose_observer_tuning` picks them for its gains (after a retuning of the PID the
    previous pair was chosen for other gains), and a line saying what was chosen; ``params``
    as it is, and why, when the rule finds no pair."""
    try:
        tuning = choose_observer_tuning(params, scalings)
    except ParamsError as exc:
        return params, (f"observer: process_noise {params.observer.process_noise:g} and "
                        f"derivative_scale {params.observer.derivative_scale:g} kept ({exc})")
    observer = replace(params.observer, process_noise=tuning.process_noise,
                       derivative_scale=tuning.derivative_scale)
    return replace(params, observer=observer), (
        f"observer: process_noise {tuning.process_noise:.4g} and derivative_scale "
        f"{tuning.derivative_scale:g} for these gains (stable sliding and stuck with the "
        f"inertia {tuning.inertia_error:.0%} off, step overshoot "
        f"{100.0 * tuning.step_overshoot:.1f} %)")
