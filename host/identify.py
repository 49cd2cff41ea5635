"""Friction identification (paper §3.2): drive-side sequences, evaluated from telemetry.

Every test runs on the drive as a sequencer programme, so nothing depends on host timing.
The host only uploads segments, waits for the sequence to finish and reads the telemetry of
exactly those ticks (tick counters).

1. **Breakaway** (f_max, per direction). An open-loop torque ramp stops on the drive at the
   first tick |gyro| exceeds the motion threshold (5e-4 rad/s, 14 sigma of the reference
   gyro's noise; DID 0xFD22). Macroscopic motion is confirmed when the integrated measured
   speed over the next 50 ms exceeds 50 µrad, beyond the pre-sliding range of a bearing, or
   when the speed is beyond half the threshold for 3 consecutive samples through the
   detection (no noise does that at 7 sigma). Both count motion in the direction of the
   applied torque only, and only up to the tick the drive cut the torque: the shaft springs
   back when the torque is cut, and that rebound is neither the breakaway nor in its
   direction. (Before this rule the rebound was what confirmed the breakaway.)
   f_max is the torque commanded on the last tick before motion. A coarse fast ramp first
   finds the range; then ``repeats`` slow ramps (0.02 N·m/s) measure, reported as mean ± spread.
2. **Constant-speed sweep** in the closed speed loop: log-spaced speeds across the Stribeck
   region, stepping down in speed one direction at a time, and linear ones above with
   alternating direction so that net travel stays small; no segment travels further than
   ``max_travel_rad``. The steady torque is averaged over the second half of each segment; a
   point counts as steady sliding when its mean speed is within 10 % of the reference, its
   torque varies by at most a quarter of its mean, and the shaft never stops (its speed
   averaged over 5 ms stays above zero). A least-squares line over
   the points above ``linear_from_rad_s`` gives f_k (intercept) and m_v (slope), eq 9, with
   residuals and 95 % intervals.
3. **Stribeck speed** by two methods: the intersection of eq 10's line f_ms + m_v·w with the
   measured curve (log-linear interpolation), and a direct least-squares fit of eq 7 (grid on
   omega_s, linear in the rest). The one whose eq 7 curve, with the identified f_max, f_k and
   m_v, fits the Stribeck-region points with the smaller RMS residual is used. Neither is
   tried, and omega_s is reported as not identified (the report's ``error``), unless a
   steady point stands a tenth of f_max - f_k above the eq 9 line: a sweep that only slid
   steadily on the flat tail says nothing about where the curve rises.
4. **Transition time**: speed steps from rest; t_yh is the time from the step to the first
   macroscopic motion and u_in the controller output on the step's first tick. λ_J is the
   least-squares fit of eq 12, t_yh = λ_J/√u_in, in log space (a power law with
   multiplicative scatter). f_yh is set to 0.99, so the sigmoid reaches
   99 % of f_max at t_yh (a choice, not a measurement).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from host.client import DriveClient, DriveError
from host.design import eq10_intercept, stribeck_magnitude
from host.sequence import BusSequenceRunner, Rig, RunTrace
from protocol.image import FrictionParams, ImageHeader
from protocol.modes import ControlMode
from protocol.scaling import Scalings
from protocol.uds import Did, SegmentFlag, SegmentSpec

MOTION_THRESHOLD_RAD_S = 5e-4
CONFIRM_TICKS = 50
CONFIRM_DISPLACEMENT_RAD = 5e-5
CONFIRM_SAMPLES = 3
F_YH = 0.99
TORQUE, SPEED, DISABLED = int(ControlMode.TORQUE), int(ControlMode.SPEED), int(
    ControlMode.DISABLED)


@dataclass
class IdentifyOptions:
    """Safe limits and test design (SI units)."""

    repeats: int = 3
    ramp_rate_nm_s: float = 0.02
    coarse_rate_nm_s: float = 0.1
    preload_rate_nm_s: float = 0.2
    """Ramps must stay slow enough that the elastic pre-sliding speed (ramp / bristle
    stiffness) stays far below the motion threshold: 0.2 N·m/s on 1500 N·m/rad is 1.3e-4 rad/s."""
    max_torque_nm: float = 1.0
    max_speed_rad_s: float = 1.0
    max_travel_rad: float = 1.0
    """No segment moves the axis further than this; sweep directions alternate, so the
    excursion from the start stays within it."""
    stribeck_speeds_rad_s: tuple[float, ...] = tuple(float(v) for v in np.geomspace(4e-4, 0.03, 10))
    linear_speeds_rad_s: tuple[float, ...] = (0.1, 0.2, 0.35, 0.5, 0.7, 1.0)
    linear_from_rad_s: float = 0.08
    segment_s: float = 0.8
    startup_speeds_rad_s: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.004)
    steady_tolerance: float = 0.1
    """A sweep point counts when its mean speed is within 10 % of the reference (steady
    sliding); stick-slip points are reported but left out of the fits."""
    steady_torque_spread: float = 0.25
    """...and when the torque's standard deviation over the window is at most this fraction
    of its mean. A loop that rings inside the pre-sliding range can hold the mean speed while
    its torque swings through zero; such a mean is not the friction."""
    stop_window_s: float = 0.005
    """...and when the shaft never stops: its speed, averaged over this window, stays above
    zero throughout. A loop that stick-slips fast can hold the mean speed with a steady torque
    while the shaft sticks and surges; its mean torque is then near the kinetic level, not the
    curve. (Speed that swings while the shaft keeps sliding still averages along the curve.)"""
    min_rise_points: int = 1
    """omega_s is identified only from a curve whose rise was seen: at least this many steady
    points, per direction, standing above the eq 9 line by ``rise_fraction`` of f_max - f_k.
    One is enough, since the breakaway fixes the top of the curve."""
    rise_fraction: float = 0.1
    startup_s: float = 0.4
    fallback_omega_s_rad_s: tuple[float, float] | None = None
    """(cw, ccw) omega_s to use where the sweep cannot identify it, e.g. from a stiffer loop's
    run or the supplier's data; the report marks it "given". None: such a run fails."""


def parse_omega_s_pair(text: str) -> tuple[float, float]:
    """``RAD_S`` (both directions) or ``CW,CCW`` -> (cw, ccw) in rad/s; ValueError if not
    positive finite numbers."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"omega_s {text!r}: expected RAD_S or CW,CCW (rad/s)") from None
    if len(values) not in (1, 2) or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"omega_s {text!r}: one or two positive speeds in rad/s")
    return (values[0], values[-1])


def limited_speed_q31(scalings: Scalings, options: IdentifyOptions, speed: float) -> int:
    """Speed reference (Q31) within the options' safe speed limit."""
    limit = options.max_speed_rad_s
    return scalings.speed_to_q31(max(-limit, min(limit, speed)))


class Identifier:
    """Runs the tests through a DriveClient (embedded emulator or a real drive)."""

    def __init__(self, client: DriveClient, options: IdentifyOptions,
                 progress: Callable[[str, float], None] | None = None,
                 rig: Rig | None = None) -> None:
        self.client = client
        self.options = options
        self.progress = progress or (lambda step, fraction: None)
        header: ImageHeader = client.image_header()
        self.scalings = header.scalings
        self.period_s = self.scalings.period_s
        self.runner = BusSequenceRunner(client, rig)
        client.write(Did.MOTION_THRESHOLD, int(self.scalings.speed_to_q31(
            MOTION_THRESHOLD_RAD_S)).to_bytes(4, "big", signed=True))

    @property
    def sim_ticks(self) -> int:
        return self.runner.sim_ticks

    # -- plumbing ------------------------------------------------------------------------
    def torque_q15(self, torque_nm: float) -> int:
        limit = self.options.max_torque_nm
        return self.scalings.torque_to_q15(max(-limit, min(limit, torque_nm)))

    def speed_q31(self, speed: float) -> int:
        return limited_speed_q31(self.scalings, self.options, speed)

    def run(self, segments: list[SegmentSpec]) -> RunTrace:
        """Run a sequence on the drive and return its telemetry, tick by tick."""
        return self.runner.run(segments)

    # -- 1. breakaway --------------------------------------------------------------------
    def _motion_tick(self, trace: RunTrace, start: int, sign: int) -> int | None:
        """First tick from ``start`` of confirmed motion in direction ``sign`` while the ramp's
        torque is still applied (the drive cuts it to 0 at detection), or None."""
        w = trace.measured_rad_s * sign
        end = len(w)
        applied = np.flatnonzero(trace.command_nm[start:] != 0.0)
        if len(applied):
            first = start + int(applied[0])
            cut = np.flatnonzero(trace.command_nm[first:] == 0.0)
            end = first + int(cut[0]) if len(cut) else len(w)
        for k in range(start, min(end + 1, len(w))):
            if w[k] > MOTION_THRESHOLD_RAD_S:
                window = w[k:k + CONFIRM_TICKS]
                reverse = np.flatnonzero(window < 0.0)
                forward = window[:reverse[0]] if len(reverse) else window
                if np.sum(forward) * self.period_s > CONFIRM_DISPLACEMENT_RAD:
                    return k
                if _run_through(w > 0.5 * MOTION_THRESHOLD_RAD_S, k) >= CONFIRM_SAMPLES:
                    return k
        return None

    def breakaway_trial(self, sign: int, low_nm: float, high_nm: float, rate_nm_s: float
                        ) -> tuple[float | None, RunTrace]:
        preload = self.scalings.ticks(max(low_nm / self.options.preload_rate_nm_s, 0.05))
        hold = self.scalings.ticks(0.1)  # let the pre-sliding transient of the preload die out
        pre = preload + hold
        ramp = self.scalings.ticks((high_nm - low_nm) / rate_nm_s)
        low_q = self.torque_q15(sign * low_nm)
        segments = [
            SegmentSpec(TORQUE, preload, 0, low_q),
            SegmentSpec(TORQUE, hold, low_q),
            SegmentSpec(TORQUE, ramp, low_q, self.torque_q15(sign * high_nm),
                        SegmentFlag.STOP_ON_MOTION),
            SegmentSpec(TORQUE, self.scalings.ticks(0.3), 0),
        ]
        trace = self.run(segments)
        k = self._motion_tick(trace, pre, sign)
        if k is None or k <= pre:
            return None, trace
        return float(abs(trace.command_nm[k - 1])), trace

    def breakaway(self, sign: int) -> dict[str, Any]:
        o = self.options
        coarse, _ = self.breakaway_trial(sign, 0.0, o.max_torque_nm, o.coarse_rate_nm_s)
        if coarse is None:
            raise DriveError(f"no breakaway below {o.max_torque_nm} N·m "
                             f"({'cw' if sign > 0 else 'ccw'})")
        values, traces = [], []
        for _ in range(o.repeats):
            value, trace = self.breakaway_trial(sign, 0.85 * coarse,
                                                min(1.3 * coarse, o.max_torque_nm),
                                                o.ramp_rate_nm_s)
            traces.append(trace)
            if value is not None:
                values.append(value)
            # return towards where we started, so repeated trials do not walk off
        if not values:
            raise DriveError("no breakaway in the slow ramps")
        return {"f_max": float(np.mean(values)), "spread": float(np.ptp(values)),
                "trials": values, "coarse": coarse, "traces": traces}

    # -- 2./3. constant-speed sweep and Stribeck speed ---------------------------------
    def sweep(self) -> dict[str, Any]:
        return constant_speed_sweep(self.run, self.scalings, self.options)

    # -- 4. transition time --------------------------------------------------------------
    def startup(self) -> dict[str, Any]:
        o = self.options
        n = self.scalings.ticks(o.startup_s)
        rows = []
        for v in o.startup_speeds_rad_s:
            for sign in (1, -1):
                segments = [SegmentSpec(SPEED, self.scalings.ticks(0.3), 0),
                            SegmentSpec(SPEED, n, self.speed_q31(sign * v)),
                            SegmentSpec(SPEED, self.scalings.ticks(0.3), 0)]
                trace = self.run(segments)
                start = self.scalings.ticks(0.3)
                k = self._motion_tick(trace, start, sign)
                u_in = abs(float(trace.command_nm[start]))
                if k is not None and u_in > 0:
                    rows.append({"speed_rad_s": sign * v, "u_in_nm": u_in,
                                 "t_yh_s": (k - start) * self.period_s})
        if not rows:
            raise DriveError("no start-up produced motion")
        u = np.array([r["u_in_nm"] for r in rows])
        # one period is the measurement's resolution: a start-up within it counts as one
        t = np.maximum(np.array([r["t_yh_s"] for r in rows]), self.period_s)
        # eq 12 is a power law, t_yh = lambda_J·u^-1/2, with multiplicative scatter: fit it in
        # log space. A least-squares fit of t against u^-1/2 is dominated by the longest
        # start-up and sets t_yh far above every other measurement; it is reported beside.
        log_lambda = float(np.mean(np.log(t) + 0.5 * np.log(u)))
        residual = np.log(t) - (log_lambda - 0.5 * np.log(u))
        x = u ** -0.5
        return {"lambda_j": math.exp(log_lambda),
                "lambda_j_linear_fit": float(np.sum(t * x) / np.sum(x * x)),
                "fit": "least squares of log t_yh = log lambda_J - log(u_in)/2",
                "log_rms": float(np.sqrt(np.mean(residual ** 2))), "runs": rows}


def constant_speed_sweep(run: Callable[[list[SegmentSpec]], RunTrace], scalings: Scalings,
                         options: IdentifyOptions) -> dict[str, Any]:
    """The closed-loop constant-speed sweep as one sequence through ``run`` (the drive over the
    bus, or the co-simulation's runner): per direction, the mean speed and torque over the
    second half of each segment, and whether that point slid steadily."""
    o = options

    def duration(v: float) -> int:
        return scalings.ticks(min(o.segment_s, o.max_travel_rad / v))

    stribeck = sorted((v for v in o.stribeck_speeds_rad_s if v <= o.max_speed_rad_s),
                      reverse=True)
    linear = sorted(v for v in o.linear_speeds_rad_s if v <= o.max_speed_rad_s)
    if min(duration(v) for v in (*stribeck, *linear)) < scalings.ticks(0.1):
        raise DriveError(f"--max-travel {o.max_travel_rad} rad is too short for "
                         f"{max((*stribeck, *linear))} rad/s (segments under 0.1 s)")
    # Run order. Through the Stribeck region each direction steps *down* in speed, so the
    # integrator only has to follow the small rise of friction from one point to the next:
    # a reversal there would need 2·f_max/(Ki·v) to wind through (seconds on a soft loop at
    # 4e-4 rad/s), far longer than a segment. Above it directions alternate, so net travel
    # stays small.
    order = [(direction, sign, v) for direction, sign in (("cw", 1), ("ccw", -1))
             for v in stribeck]
    order += [(direction, sign, v) for v in linear
              for direction, sign in (("cw", 1), ("ccw", -1))]
    segments = [SegmentSpec(SPEED, duration(v), limited_speed_q31(scalings, o, sign * v))
                for _, sign, v in order]
    segments.append(SegmentSpec(SPEED, scalings.ticks(0.2), 0))
    trace = run(segments)
    points: dict[str, list[dict[str, Any]]] = {"cw": [], "ccw": []}
    at = 0
    for (direction, sign, v), segment in zip(order, segments[:-1], strict=True):
        seg = segment.duration_ticks
        window = slice(at + seg // 2, at + seg)
        at += seg
        speeds = trace.measured_rad_s[window] * sign
        averaging = min(scalings.ticks(o.stop_window_s), len(speeds))
        slowest = float(np.min(np.convolve(speeds, np.full(averaging, 1.0 / averaging),
                                           mode="valid")))
        speed = float(np.mean(speeds))
        friction = float(np.mean(trace.command_nm[window])) * sign
        spread = float(np.std(trace.command_nm[window]))
        points[direction].append({
            "speed_rad_s": speed,
            "reference_rad_s": v,
            "friction_nm": friction,
            "torque_std_nm": spread,
            "min_speed_rad_s": slowest,
            "steady": abs(speed - v) <= o.steady_tolerance * v
            and spread <= o.steady_torque_spread * abs(friction) and slowest > 0.0,
        })
    for direction_points in points.values():
        direction_points.sort(key=lambda p: p["reference_rad_s"])
    return {"points": points, "trace": trace}


def _run_through(flags: np.ndarray, k: int) -> int:
    """Length of the run of True in ``flags`` that contains index ``k`` (0 if flags[k] is False)."""
    if not flags[k]:
        return 0
    before = np.flatnonzero(~flags[:k][::-1])
    after = np.flatnonzero(~flags[k:])
    start = k - (int(before[0]) if len(before) else k)
    end = k + (int(after[0]) if len(after) else len(flags) - k)
    return end - start


def fit_line(points: list[dict[str, float]], from_speed: float) -> dict[str, float]:
    """Eq 9: least squares F = f_k + m_v·w over the high-speed points, with 95 % intervals."""
    w = np.array([p["speed_rad_s"] for p in points if p["reference_rad_s"] >= from_speed])
    f = np.array([p["friction_nm"] for p in points if p["reference_rad_s"] >= from_speed])
    if len(w) < 3:
        raise DriveError("fewer than three sweep points above the linear-fit speed")
    a = np.column_stack([np.ones_like(w), w])
    coef, *_ = np.linalg.lstsq(a, f, rcond=None)
    residuals = f - a @ coef
    dof = max(len(w) - 2, 1)
    sigma2 = float(np.sum(residuals ** 2) / dof)
    cov = sigma2 * np.linalg.inv(a.T @ a)
    half = 1.96 * np.sqrt(np.diag(cov))
    return {"f_k": float(coef[0]), "m_v": float(coef[1]), "f_k_ci95": float(half[0]),
            "m_v_ci95": float(half[1]), "residual_rms_nm": float(np.sqrt(np.mean(residuals ** 2))),
            "points": len(w)}


def stribeck_by_intersection(points: list[dict[str, float]], f_max: float, f_k: float,
                             m_v: float) -> float | None:
    """Eq 10: where F(w) - m_v·w falls through f_ms (log-linear interpolation)."""
    f_ms = eq10_intercept(f_max, f_k)
    pts = sorted((p["speed_rad_s"], p["friction_nm"] - m_v * p["speed_rad_s"]) for p in points
                 if p["speed_rad_s"] > 0)
    for (w0, g0), (w1, g1) in itertools.pairwise(pts):
        if g0 >= f_ms > g1:
            x = (g0 - f_ms) / (g0 - g1)
            return float(math.exp(math.log(w0) + x * (math.log(w1) - math.log(w0))))
    return None


def stribeck_by_fit(points: list[dict[str, float]]) -> dict[str, float]:
    """Direct least squares of eq 7: grid on omega_s, linear in (f_k, f_max - f_k, m_v)."""
    w = np.array([p["speed_rad_s"] for p in points if p["speed_rad_s"] > 0])
    f = np.array([p["friction_nm"] for p in points if p["speed_rad_s"] > 0])
    best = None
    for ws in np.geomspace(1e-4, 0.1, 400):
        a = np.column_stack([np.ones_like(w), np.exp(-(w / ws) ** 2), w])
        coef, *_ = np.linalg.lstsq(a, f, rcond=None)
        rms = float(np.sqrt(np.mean((f - a @ coef) ** 2)))
        if best is None or rms < best[0]:
            best = (rms, ws, coef)
    rms, ws, coef = best
    return {"omega_s": float(ws), "f_k": float(coef[0]), "f_max": float(coef[0] + coef[1]),
            "m_v": float(coef[2]), "residual_rms_nm": rms}


def stribeck_rms(points: list[dict[str, float]], f_max: float, f_k: float, m_v: float,
                 omega_s: float, below: float) -> float:
    """RMS of eq 7 (given parameters) over the points below ``below`` rad/s."""
    sel = [p for p in points if 0 < p["speed_rad_s"] < below]
    if not sel:
        return math.inf
    model = FrictionParams(f_max=f_max, f_k=f_k, omega_s=omega_s, m_v=m_v)
    err = [p["friction_nm"] - stribeck_magnitude(model, p["speed_rad_s"]) for p in sel]
    return float(np.sqrt(np.mean(np.square(err))))


def fit_direction(points: list[dict[str, Any]], breakaway: dict[str, Any],
                  o: IdentifyOptions) -> tuple[dict[str, float | None], dict[str, Any]]:
    """One direction's friction from its breakaway and sweep points: (the four parameters,
    the details). f_k and m_v come from the eq 9 line, omega_s from the better of eq 10 and an
    eq 7 fit; omega_s is None, with the reason in the details, when fewer than
    ``o.min_rise_points`` steady points show the curve's rise above that line."""
    pts = [p for p in points if p["steady"]]
    line = fit_line(pts, o.linear_from_rad_s)
    f_max = breakaway["f_max"]
    details: dict[str, Any] = {
        "breakaway": {k: v for k, v in breakaway.items() if k != "traces"},
        "line_eq9": line,
        "unsteady_points": [p["reference_rad_s"] for p in points if not p["steady"]],
    }
    friction: dict[str, float | None] = {"f_max": f_max, "f_k": line["f_k"], "omega_s": None,
                                         "m_v": line["m_v"]}
    rise = o.rise_fraction * (f_max - line["f_k"])
    risen = [p for p in pts
             if p["friction_nm"] - line["f_k"] - line["m_v"] * p["speed_rad_s"] >= rise]
    if len(risen) < o.min_rise_points:
        details["omega_s_method"] = None
        unsteady = details["unsteady_points"]
        details["omega_s_reason"] = (
            f"not identified: {len(risen)} steady sweep point(s) above the eq 9 line by "
            f"{o.rise_fraction:.0%} of f_max - f_k, {o.min_rise_points} needed, so the "
            "Stribeck rise was not seen; "
            + (f"not sliding steadily at {', '.join(f'{v:.2g}' for v in unsteady)} rad/s (the "
               "speed loop stick-slips or rings there)" if unsteady
               else "every point slid steadily: omega_s may lie below the slowest sweep speed"))
        return friction, details
    inter = stribeck_by_intersection(pts, f_max, line["f_k"], line["m_v"])
    fit = stribeck_by_fit(pts)
    candidates = {"eq10_intersection": inter, "eq7_least_squares": fit["omega_s"]}
    scores = {name: stribeck_rms(pts, f_max, line["f_k"], line["m_v"], ws,
                                 o.linear_from_rad_s) if ws else math.inf
              for name, ws in candidates.items()}
    chosen = min(scores, key=scores.get)
    friction["omega_s"] = candidates[chosen]
    details.update({
        "omega_s_eq10": inter, "omega_s_eq7_fit": fit, "omega_s_rms_nm": scores,
        "omega_s_method": chosen,
        "omega_s_reason": (f"{chosen}: smaller RMS of eq 7 over the Stribeck-region points "
                           f"({scores[chosen] * 1e3:.3f} mN·m)"),
    })
    return friction, details


def fit_both_directions(points: dict[str, list[dict[str, Any]]],
                        breakaways: dict[str, dict[str, Any]], o: IdentifyOptions
                        ) -> dict[str, Any]:
    """Both directions' friction (:func:`fit_direction`) as report entries: ``cw``, ``ccw``,
    ``details``; ``o.fallback_omega_s_rad_s`` fills an unidentified omega_s (``warnings``
    says so); ``error`` names any omega_s still missing."""
    report: dict[str, Any] = {"details": {}}
    warnings = []
    for direction, fallback in zip(("cw", "ccw"), o.fallback_omega_s_rad_s or (None, None),
                                   strict=True):
        friction, details = fit_direction(points[direction], breakaways[direction], o)
        if friction["omega_s"] is None and fallback is not None:
            friction["omega_s"] = fallback
            details["omega_s_method"] = "given"
            details["omega_s_reason"] = (f"given as {fallback:.6g} rad/s; the sweep's was "
                                         + details["omega_s_reason"])
            warnings.append(f"{direction}: omega_s {fallback:.6g} rad/s is given, not "
                            "identified (the sweep did not see the Stribeck rise)")
        report[direction], report["details"][direction] = friction, details
    unidentified = [d for d in ("cw", "ccw") if report[d]["omega_s"] is None]
    if unidentified:
        report["error"] = (f"omega_s not identified ({', '.join(unidentified)}): "
                           + "; ".join(f"{d}: {report['details'][d]['omega_s_reason']}"
                                       for d in unidentified))
    if warnings:
        report["warnings"] = warnings
    return report


def identify(client: DriveClient, options: IdentifyOptions | None = None,
             progress: Callable[[str, float], None] | None = None,
             rig: Rig | None = None) -> dict[str, Any]:
    """The whole identification; returns the JSON-ready result (SI units, magnitudes).
    With ``rig`` (the emulator) every test starts from a restarted axis: reproducible."""
    o = options or IdentifyOptions()
    ident = Identifier(client, o, progress, rig)
    start = time.monotonic()
    report: dict[str, Any] = {"details": {}}
    steps = 5
    client.enable()
    try:
        results = {}
        for i, (direction, sign) in enumerate((("cw", 1), ("ccw", -1))):
            ident.progress(f"breakaway {direction}", i / steps)
            results[direction] = ident.breakaway(sign)
        ident.progress("constant-speed sweep", 2 / steps)
        sweep = ident.sweep()
        ident.progress("start-up transition time", 3 / steps)
        startup = ident.startup()
    finally:
        try:
            client.disable()
            ident.runner.close()
        except DriveError:
            pass
    ident.progress("fitting", 4 / steps)
    report.update(fit_both_directions(sweep["points"], results, o))
    report["lambda_j"] = startup["lambda_j"]
    report["details"]["lambda_j_fit"] = {k: startup[k] for k in ("fit", "log_rms",
                                                                 "lambda_j_linear_fit")}
    report["f_yh"] = F_YH
    report["details"]["startup"] = startup["runs"]
    report["sim_time_s"] = ident.sim_ticks * ident.period_s
    report["elapsed_s"] = time.monotonic() - start
    report["_sweep"] = sweep
    report["_breakaway_traces"] = {d: results[d]["traces"] for d in ("cw", "ccw")}
    ident.progress("done", 1.0)
    return report
