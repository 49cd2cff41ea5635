"""The rule for the friction observer's two knobs, the process noise and the share of the
PID's derivative its loop runs (:func:`choose_observer_tuning`), from the axis's figures
and the linear loop of :mod:`host.observer_loop`, never from the experiments."""


from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from host.observer_loop import model_off_axis, spectral_radius, step_overshoot
from host.observer_model import ObserverModel, kalman_gains, observer_model
from host.params import ControllerParams, ObserverParams, ParamsError
from protocol.image import (
    FeatureFlag,
)
from protocol.scaling import GAIN_FRAC_BITS, INT32_MAX, Scalings

INERTIA_ERROR = 0.3
"""The rule's robustness: the linear loop must stay stable with the model's inertia 30 % above
and 30 % below the axis's (the axis 1/1.3 and 1/0.7 times the model's)."""
PROCESS_NOISE_GRID = tuple(10.0 ** (e / 4) for e in range(8, 25))
"""Candidates for the rule, N²·m²/s³: 1e2 to 1e6 in quarter decades."""


ROBUSTNESS_STEPS = (INERTIA_ERROR, INERTIA_ERROR / 2, 0.0)
"""The inertia errors the rule asks the loop to survive, in the order it relaxes them."""
DERIVATIVE_SCALES = (1.0, 0.5, 0.25, 0.0)
"""Candidates for ``observer.derivative_scale``: the tuned kd, down to none."""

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


def _fitting_candidates(params: ControllerParams, model: ObserverModel, scalings: Scalings
                        ) -> list[tuple[float, float]]:
    """Every (derivative scale, process noise) of :data:`DERIVATIVE_SCALES` and
    :data:`PROCESS_NOISE_GRID` whose model and gain fit the image's Q8.23 coefficients;
    ParamsError when the model or every gain does not."""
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
    return [(scale, q) for scale in DERIVATIVE_SCALES for q in noises]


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

    candidates = _fitting_candidates(params, model, scalings)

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
