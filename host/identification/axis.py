"""The axis test's fits (tests 6 and 7): the inertia and the gyro's lag and delay.

**Inertia** (what the friction observer's model needs, with the gyro's lag): per
direction, the closed speed loop steps between two speeds well above every Stribeck
speed (0.3 and 0.7 rad/s: ramps of 50 ms, 8 rad/s², each speed held 0.1 s,
``axis_cycles`` times), where the friction is f_k + m_v·w: J·θ'' = u(t - δ) - c - b·θ'
with the encoder's angle θ (exact but for its count, no lag) and the commanded torque u.
Integrated twice, the model is linear in (1/J, c/J, b/J) and the window's start angle
and speed, so one least-squares fit of the angle gives J with the friction as nuisance
parameters (:func:`inertia_fit`), nothing differentiated. δ, the torque's delay after
the sample (sensor frame, compute slot, actuator frame, and the current loop's lag as its
time constant), is fitted as well, by the smallest residual (0.63 ms over the embedded
emulator's bus: 0.425 ms and 0.2 ms at 800 Hz; 1.2 ms with a 200 Hz current loop, J
unchanged). Taking δ as 0 instead costs 0.2-0.5 % of J on the co-simulation, the 0.37 ms
actuation delay alone 0.05-0.16 %, the fitted δ leaves under 0.06 %. The directions'
mean is the inertia; a direction whose shaft slowed below ``linear_from_rad_s`` (a speed
loop that rings) is left out, with a warning.
Chosen by measurement over open-loop torque doublets while sliding (±0.15 N·m about the
friction, the speed up and back): they give J within 0.15 % on the co-simulation whatever
δ is taken as (friction and delay cancel between the up and down pulses), but their speed
excursion is ΔT·t/J, so a pulse has to be sized from the inertia it is to measure (one
sized for the reference overshoots by twice as much on half its inertia); the speed loop
keeps the steps within the speed and travel limits on any inertia, and with δ fitted it is
as exact. The holds between the ramps are for loops that ring: a triangle without them
built up a poorly damped loop's ringing (0.5× the inertia, a 40 Hz gyro two samples late)
from one ramp to the next until the shaft all but stopped.

**Gyro lag**, from the same runs: the gyro as a first-order lag (bandwidth) followed by an
integer delay of D samples, fitted as the map from the encoder's angle to the integrated
gyro (:func:`gyro_lag_fit`). Integrating the gyro (trapezoids), not differentiating the
encoder, keeps the encoder's count (6 µrad) from becoming 6 mrad/s of speed noise. The
lag of the angle (its samples joined by straight lines, the first-order hold, which
commits the same O(T²·θ'') error as the trapezoids, so the two cancel) is shifted by D
samples and fitted to the integrated gyro with a scale factor, an offset and a bias
(linear); the bandwidth by grid and parabola on each D from 0 to
``gyro_max_delay_samples``, and the pair with the smallest residual wins. A lag and a
delay look alike at low frequency (both shift the signal by about tau + D·T); the
steps of acceleration at the ramps' ends tell them apart: over the embedded emulator's
bus the next-best D leaves 4-15 times the winner's residual (about 1 µrad). Neither the
torque's delay nor the current loop enters: the fit maps measured motion to the gyro.
Each run starts at rest, and the base must be still: the encoder measures the angle
relative to the base, the gyro the inertial rate.
The observer models at most 2 samples of delay: a longer one is reported as measured,
and its params get 2 samples with the rest folded into the lag (tau + (D - 2)·T, the
same shift at low frequency), with a warning (:mod:`host.identification.report`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

AXIS_START_S = 0.15
"""The inertia test's run starts with a ramp from rest to its low speed over this long (s)
(and ends with one back)..."""
AXIS_HOLD_S = 0.15
"""...holds the low speed this long before the first step (s): the breakaway and the
Stribeck region lie behind it, and the fit's window starts here..."""
AXIS_END_HOLD_S = 0.1
"""...and this long after the last one (s), where the window ends..."""
AXIS_REST_S = 0.2
"""...and rests this long at the end (s)."""
TORQUE_DELAYS_PERIODS = np.linspace(0.0, 2.0, 101)
"""The torque delays :func:`inertia_fit` tries, in control periods (then a parabola through
the best three): the actuation delay is under a period, and the current loop's lag adds its
time constant (0.2 ms at 800 Hz)."""
GYRO_BANDWIDTHS_PERIODS = np.geomspace(1e-3, 2.0, 400)
"""The bandwidths :func:`gyro_lag_fit` tries, times the control period (1 Hz to 2 kHz at
1 kHz; 1.9 % apart, then a parabola through the best three): a lag much faster than a
period cannot be told from none."""


def torque_double_integral(command_nm: np.ndarray, period_s: float, delay_s: float
                           ) -> np.ndarray:
    """The torque's double integral over time at each sample instant (N·m·s²), from the
    first: command k acts from ``delay_s`` after sample k until ``delay_s`` after sample k + 1
    (zero-order hold; nothing before command 0). Exact for such a torque."""
    u = np.asarray(command_nm, dtype=float)
    whole = min(int(delay_s // period_s), len(u))
    u = np.concatenate([np.zeros(whole), u[:len(u) - whole]])  # a whole-period delay
    rest = period_s - (delay_s - whole * period_s)  # from the shifted instant to the sample
    # the first integral at the shifted instants t_k + fraction is a running sum; the second
    # integrates its straight pieces exactly
    first = np.concatenate([[0.0], np.cumsum(u[:-1]) * period_s])
    second = np.concatenate([[0.0], np.cumsum(0.5 * (first[1:] + first[:-1])) * period_s])
    out = np.zeros(len(u))
    out[1:] = second[:-1] + first[:-1] * rest + u[:-1] * (0.5 * rest * rest)
    return out


def _cumulative_trapezoid(values: np.ndarray, period_s: float) -> np.ndarray:
    """Running trapezoidal integral of samples one period apart, from 0 at the first."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1])) * period_s])


def _inertia_regression(angle_rad: np.ndarray, double_integral: np.ndarray,
                        angle_integral: np.ndarray, period_s: float, window: slice
                        ) -> tuple[np.ndarray, float]:
    """Least squares of the window's angle on 1, t, t²/2, the torque's double integral and
    the angle's integral: (coefficients, sum of squared residuals in rad²)."""
    t = np.arange(len(angle_rad))[window] * period_s
    t = t - t[0]
    a = np.column_stack([np.ones_like(t), t, -0.5 * t * t, double_integral[window],
                         -angle_integral[window]])
    coef, *_ = np.linalg.lstsq(a, angle_rad[window], rcond=None)
    residual = angle_rad[window] - a @ coef
    return coef, float(residual @ residual)


def _parabola_offset(costs, k: int) -> float:
    """Where the parabola through ``costs`` at k - 1, k, k + 1 has its vertex, in grid steps
    from k (0 when it does not curve upwards): the sub-grid refinement of a grid search's
    minimum at an inner point k."""
    c0, c1, c2 = costs[k - 1:k + 2]
    curvature = c0 - 2.0 * c1 + c2
    return float(0.5 * (c0 - c2) / curvature) if curvature > 0.0 else 0.0


def inertia_fit(angle_rad: np.ndarray, command_nm: np.ndarray, period_s: float,
                window: slice, delays_s: np.ndarray | None = None) -> dict[str, Any]:
    """The axis's inertia from a run that slides one way through ``window`` (ticks), where
    friction is c + b·w (Coulomb and viscous; c signed with the motion): J·θ'' = u(t - δ) -
    c - b·θ', integrated twice from the window's start, θ = θ0 + v0·t + (U(t) - c·t²/2 -
    b·∫θ)/J with U the torque's double integral (:func:`torque_double_integral`): linear in
    (θ0, v0, 1/J, c/J, b/J) for a given torque delay δ. ``angle_rad``: the encoder's, per
    tick from the run's start; ``command_nm``: the torque commanded on each tick.

    δ is the one of ``delays_s`` (default: :data:`TORQUE_DELAYS_PERIODS`) with the smallest
    residual, refined by a parabola through its neighbours. Returns ``inertia_kg_m2``
    (None unless positive), ``friction_nm`` (c), ``viscous_nm_s_per_rad`` (b),
    ``torque_delay_s`` (δ), ``residual_rms_rad`` and ``samples``."""
    angle = np.asarray(angle_rad, dtype=float)
    angle_integral = _cumulative_trapezoid(angle, period_s)
    delays = TORQUE_DELAYS_PERIODS * period_s if delays_s is None else np.asarray(delays_s)

    def fit(delay: float) -> tuple[np.ndarray, float]:
        return _inertia_regression(angle, torque_double_integral(command_nm, period_s, delay),
                                   angle_integral, period_s, window)

    costs = [fit(float(d))[1] for d in delays]
    k = int(np.argmin(costs))
    delay = float(delays[k])
    if 0 < k < len(delays) - 1:
        delay += float(delays[k + 1] - delays[k]) * _parabola_offset(costs, k)
    coef, cost = fit(delay)
    samples = len(angle[window])
    inverse = float(coef[3])
    return {"inertia_kg_m2": 1.0 / inverse if inverse > 0.0 else None,
            "friction_nm": float(coef[2] / inverse) if inverse else None,
            "viscous_nm_s_per_rad": float(coef[4] / inverse) if inverse else None,
            "torque_delay_s": delay, "residual_rms_rad": math.sqrt(cost / samples),
            "samples": samples}


def first_order_hold_lag(angle_rad: np.ndarray, tau_s: np.ndarray, period_s: float
                         ) -> np.ndarray:
    """A first-order lag of time constant tau (each of ``tau_s``, s) applied to the angle,
    from rest at its first sample, at each sample: exact for an angle that moves in straight
    lines between its samples (the first-order hold). Shape (len(tau_s), len(angle_rad))."""
    x = np.asarray(angle_rad, dtype=float)
    tau = np.asarray(tau_s, dtype=float)
    a = np.exp(-period_s / tau)
    now = 1.0 - tau * (1.0 - a) / period_s  # weight of the sample the step ends on
    before = (1.0 - a) - now  # ...and of the one it starts from
    out = np.zeros((len(tau), len(x)))
    for k in range(len(x) - 1):
        out[:, k + 1] = a * out[:, k] + now * x[k + 1] + before * x[k]
    return out


@dataclass(frozen=True)
class _GyroRecord:
    """One run prepared for :func:`gyro_lag_fit`: the integrated gyro (rad), and an
    orthonormal basis of what the fit takes out freely (an offset, and a bias growing with
    time)."""

    angle_rad: np.ndarray
    integrated_rad: np.ndarray
    basis: np.ndarray

    @classmethod
    def of(cls, angle_rad: np.ndarray, gyro_rad_s: np.ndarray, period_s: float
           ) -> _GyroRecord:
        angle = np.asarray(angle_rad, dtype=float)
        t = np.arange(len(angle)) * period_s
        basis, _ = np.linalg.qr(np.column_stack([np.ones_like(t), t]))
        return cls(angle - angle[0], _cumulative_trapezoid(np.asarray(gyro_rad_s, dtype=float),
                                                          period_s), basis)

    def costs(self, lagged: np.ndarray, delay: int) -> tuple[np.ndarray, np.ndarray]:
        """(sum of squared residuals in rad², scale factor) for each row of ``lagged``
        (:func:`first_order_hold_lag`) delayed by ``delay`` samples."""
        shifted = np.zeros_like(lagged)
        shifted[:, delay:] = lagged[:, :lagged.shape[1] - delay]
        shifted -= (shifted @ self.basis) @ self.basis.T
        target = self.integrated_rad - self.basis @ (self.basis.T @ self.integrated_rad)
        power = np.einsum("ij,ij->i", shifted, shifted)
        cross = shifted @ target
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(power > 0.0, cross / power, 0.0)
        return target @ target - scale * cross, scale


def gyro_lag_fit(records: list[tuple[np.ndarray, np.ndarray]], period_s: float,
                 max_delay_samples: int = 5) -> dict[str, Any]:
    """The gyro's lag from runs that start at rest: ``records`` of (the encoder's angle in
    rad, the gyro in rad/s), one sample a period. The model: the gyro's sample is a
    first-order lag (bandwidth f, tau = 1/(2π·f)) of the shaft's speed, D samples late, times
    a scale factor, plus a bias; integrated (trapezoids), the first-order-hold lag of the
    angle (:func:`first_order_hold_lag`) shifted by D, times the scale, plus an offset and
    the bias times t, per record (linear). For each D from 0 to ``max_delay_samples`` the
    bandwidth of :data:`GYRO_BANDWIDTHS_PERIODS` with the smallest residual over all records,
    refined by a parabola in log f; the (f, D) with the smallest residual wins.

    Returns ``bandwidth_hz``, ``delay_samples``, ``residual_rms_rad`` (of the integrated
    gyro), ``scale_factor`` and ``bias_rad_s`` (per record), ``by_delay`` (each D's best
    bandwidth and residual: how clearly the winner won), and ``at_limit`` when the winner
    lies on the edge of what was tried (a delay of ``max_delay_samples`` is a lower bound;
    a bandwidth at the grid's top, no lag to be seen)."""
    prepared = [_GyroRecord.of(angle, gyro, period_s) for angle, gyro in records]
    bandwidths = GYRO_BANDWIDTHS_PERIODS / period_s
    taus = 1.0 / (2.0 * math.pi * bandwidths)
    lagged = [first_order_hold_lag(r.angle_rad, taus, period_s) for r in prepared]
    samples = sum(len(r.angle_rad) for r in prepared)

    def evaluate(bandwidth_hz: float, delay: int) -> tuple[float, list[float], list[float]]:
        """(sum of squared residuals, scale factors, biases) at one (f, D)."""
        tau = np.array([1.0 / (2.0 * math.pi * bandwidth_hz)])
        cost, scales, biases = 0.0, [], []
        for record in prepared:
            lag = first_order_hold_lag(record.angle_rad, tau, period_s)
            c, scale = record.costs(lag, delay)
            cost += float(c[0])
            scales.append(float(scale[0]))
            shifted = np.zeros(len(record.angle_rad))
            shifted[delay:] = lag[0, :len(shifted) - delay]
            rest = record.integrated_rad - scale[0] * shifted
            t = np.arange(len(rest)) * period_s
            biases.append(float(np.polyfit(t, rest, 1)[0]))
        return cost, scales, biases

    by_delay = []
    for delay in range(max_delay_samples + 1):
        costs = sum(record.costs(lag, delay)[0] for record, lag in zip(prepared, lagged,
                                                                        strict=True))
        k = int(np.argmin(costs))
        bandwidth = float(bandwidths[k])
        if 0 < k < len(bandwidths) - 1:  # the grid is geometric: the offset is in its log
            bandwidth *= float(bandwidths[k + 1] / bandwidths[k]) ** _parabola_offset(costs, k)
        cost, scales, biases = evaluate(bandwidth, delay)
        by_delay.append({"delay_samples": delay, "bandwidth_hz": bandwidth,
                         "residual_rms_rad": math.sqrt(max(cost, 0.0) / samples),
                         "scale_factor": scales, "bias_rad_s": biases,
                         "grid_edge": k in (0, len(bandwidths) - 1)})
    best = min(by_delay, key=lambda row: row["residual_rms_rad"])
    return {"bandwidth_hz": best["bandwidth_hz"], "delay_samples": best["delay_samples"],
            "residual_rms_rad": best["residual_rms_rad"], "scale_factor": best["scale_factor"],
            "bias_rad_s": best["bias_rad_s"],
            "at_limit": best["grid_edge"] or best["delay_samples"] == max_delay_samples,
            "by_delay": [{k: row[k] for k in ("delay_samples", "bandwidth_hz",
                                              "residual_rms_rad")} for row in by_delay]}


