"""The speed loop with the friction observer, linear and in float (the design model):
broken at the torque command (:func:`open_loop`), its margins, its spectral radius
sliding and stuck in the pre-sliding spring, its step response, and how far an error
per tick moves the command. Pure numpy; no I/O."""


from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from host.observer_model import ObserverModel, kalman_gain, observer_model
from host.params import ControllerParams, ObserverParams
from protocol.image import (
    FeatureFlag,
)
from protocol.scaling import Scalings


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
    plant_params = ObserverParams(**{**vars(o), "model": plant_model,
                                     "inertia_kg_m2": o.inertia_kg_m2 * inertia_scale})
    plant = observer_model(plant_params, scalings, max_states=None,  # the axis, not the image
                           stiffness_nm_per_rad=stiffness_nm_per_rad)
    friction = ("r",) if stiffness_nm_per_rad > 0.0 else ("f", "r")  # a spring is the axis's
    keep = [k for k, name in enumerate(plant.names) if name not in friction]
    model = observer_model(o, scalings)
    n_c, controller = _speed_controller(params, scalings, model,
                                        kalman_gain(model, o, scalings) if observer else None)
    a_c, b_c, c_c, d_c = _linear_map(controller, n_c,
                                     2 + (len(model.names) if observer else 0))
    p_phi = plant.phi[np.ix_(keep, keep)]
    p_prev, p_new = plant.gamma_prev[keep], plant.gamma_new[keep]
    p_c = plant.c[keep]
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
    b_err = np.zeros((len(a), 1 + (len(model.names) if observer else 0)))
    b_err[n_p + 1:] = b_c[:, 1:]
    return OpenLoop(a, b, c, b_err, d_c[0, 1:])


ControllerMap = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""(state, inputs) -> (next state, [command]) of one tick of a linear controller."""


def _speed_controller(params: ControllerParams, scalings: Scalings, model: ObserverModel,
                      gain: np.ndarray | None) -> tuple[int, ControllerMap]:
    """The tick as a linear map, in normalised units: the speed PID (the image's gains, kd
    times the observer's ``derivative_scale`` with it) and, with the observer's ``gain``,
    the observer in place of the integral. Inputs: the gyro reading, an error added to the
    command, errors added to the observer's next state. Returns (its number of states, the
    map)."""
    observer = gain is not None
    o = params.observer
    t = scalings.period_s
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
        if gain is not None:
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

    return n_c, controller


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


