"""The constant-speed sweep (test 3): its plan, its re-runs, and how each point is judged.

**Constant-speed sweep** in the closed speed loop: log-spaced speeds across the Stribeck
region, stepping down in speed one direction at a time, and linear ones above with
alternating direction so that net travel stays small; no segment travels further than
``max_travel_rad``. Each point's torque is averaged over a window at the end of its
segment; a point counts as steady sliding when its mean speed is within 10 % of the
reference, its torque varies by at most a quarter of its mean, the shaft never stops (its
speed averaged over 5 ms stays above zero), and its torque has **settled** (below). A
least-squares line over the points above ``linear_from_rad_s`` gives f_k (intercept) and
m_v (slope), eq 9, with residuals and 95 % intervals.

*Settling with frictional memory.* After a speed change a friction with memory relaxes
over a slip distance L of *travel*, so a slow point needs seconds where a fast one needs
milliseconds, and the torque alone cannot say whether it has settled: the memory's
effect depends steeply on its state (the Stribeck excess of a rate-and-state contact
only appears once the contact is nearly as old as its steady age), so a state still far
from its steady value can leave the torque flat at f_k, drifting by less than its noise.
A step-down chain of short points then compounds the lag point after point and shows a
flat curve where the steady one rises (that hid omega_s on a low-Stribeck plant). So the
decision is made in units of travel, with L measured on the same sweep:

- *L* is fitted per point (:func:`relaxation_fit`) as a first-order memory: a state that
  relaxes over travel towards its steady value at the *measured* speed, starting from the
  speed step the point was reached by, and a torque smooth in that state. The measured
  speed is needed because the speed loop takes part: a friction rising as the contact ages
  slows the shaft until the integrator catches up, the slower shaft ages the contact
  faster, and the closed-loop torque relaxes over noticeably less than L (by about the
  torque's sensitivity over the integral gain: 30 % at L = 0.5 mrad on the reference
  loop). A direction's L is the median of its accepted fits, reported as
  ``memory_relaxation_rad``; none is accepted where no torque relaxed measurably (no
  memory, or one shorter than the loop's own transient), and then no travel is required.
  A torque still relaxing at the end of its segment only bounds L from below (the
  segment's travel); with nothing better that bound serves, and re-runs are planned for
  twice it, so that a memory longer than the first pass cannot pass for none.
- A point has settled only when (a) its contact state had come within
  ``settle_state_fraction`` of its steady value before the window: the log-speed step it
  was reached by, |ln(v_before/v)|, times e^(-travel/L) (a start from rest or through a
  reversal counts as a step of 1000×), so that the torque in the window depends on the
  state almost linearly and a lag can no longer hide; and (b) the relaxation its window
  still holds, the drift between the window's halves extrapolated with L (for a window of
  travel W, (1 + q)/(2(1 - q)) times the drift, q = e^(-W/2L), never less than the drift),
  is within 0.5 % of the mean plus three standard errors (from block means about their
  trend, so that a trend does not pass for noise).
- The first pass runs every point at least ``segment_travel_rad`` (two thirds before the
  window, a third in it) and half of ``segment_s`` in each part: a guess that settles a
  2 mrad memory at once. Points that have not settled are run again, in up to
  ``sweep_rounds`` further sequences, each direction stepping down after a run-in at its
  fastest Stribeck speed, each point long enough from the point before it in that
  sequence for (a) (planned with L a quarter longer than measured: the estimate moves as
  points are added), and for the torque's whole relaxation (what its run showed plus
  what was left) to shrink, one e-fold per L, to half the 0.5 % of (b); within
  ``max_segment_s`` and the travel limit. A longer memory than the guess, or a steeper
  curve, so costs time only where the data shows it. A point still unsettled is left
  out of the fits with the reason.

Rejected alternatives: a fixed number of relaxation lengths at every point (the slow,
flat top of the curve would cost as much as its steep part) and approaching each point
from both sides (twice the travel everywhere).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from host.client import DriveError
from host.identification.memory import (
    RELAXATION_MIN_S,
    RELAXATION_SKIP_S,
    relaxation_fit,
    relaxation_length,
    torque_settling,
)
from host.identification.options import SPEED, IdentifyOptions, limited_speed_q31
from host.sequence import RunTrace
from protocol.scaling import Scalings
from protocol.uds import SegmentSpec


def constant_speed_sweep(run: Callable[[list[SegmentSpec]], RunTrace], scalings: Scalings,
                         options: IdentifyOptions) -> dict[str, Any]:
    """The closed-loop constant-speed sweep through ``run`` (the drive over the bus, or the
    co-simulation's runner): per direction, the mean speed and torque over each point's
    window, and whether that point slid steadily with its torque settled. Points that had
    not settled are run again, longer, in further sequences (module docstring, step 3).

    Returns ``points`` (per direction, by speed: each point's latest run), ``traces`` (one
    per sequence), ``rerun_points`` (re-runs, all rounds), ``rounds``, ``relaxation_rad``
    (the measured relaxation length per direction, None where none was resolved),
    ``relaxation_at_least_rad`` (where only a lower bound was: a memory longer than every
    segment) and ``relaxation_fits_rad`` (every per-point length)."""
    o = options
    plan, stribeck = _first_pass(scalings, o)
    latest: dict[tuple[str, float], dict[str, Any]] = {}
    history: dict[str, list[dict[str, Any]]] = {"cw": [], "ccw": []}
    traces = []
    reruns = 0
    relaxation: dict[str, float | None] = {"cw": None, "ccw": None}
    bounded = {"cw": True, "ccw": True}
    for round_ in range(o.sweep_rounds + 1):
        if round_ > 0:
            plan = _rerun_plan(list(latest.values()), relaxation, bounded, scalings, o,
                               stribeck)
            if not any(s.measured for s in plan):
                break
            reruns += sum(s.measured for s in plan)
        result = _sweep_run(run, scalings, o, plan)
        traces.append(result["trace"])
        for point in result["points"]:
            point["round"] = round_
            latest[(point["direction"], point["reference_rad_s"])] = point
            history[point["direction"]].append(point)
        relaxation = {d: relaxation_length(history[d]) for d in history}
        bounded = {d: not any(p["relaxation_rad"] for p in history[d]) for d in history}
        for point in latest.values():
            judge_sweep_point(point, relaxation[point["direction"]], o)
    else:  # the rounds are used up: would any point still have run longer?
        _rerun_plan(list(latest.values()), relaxation, bounded, scalings, o, stribeck)
    return _sweep_result(latest, history, relaxation, traces, reruns)


def _first_pass(scalings: Scalings, o: IdentifyOptions) -> tuple[list[SweepSegment],
                                                                   list[float]]:
    """The sweep's first sequence (a run-in, then every speed each way in the run order)
    and the Stribeck speeds it covers, fastest first (rad/s); DriveError when the travel
    limit leaves a segment under 0.1 s."""

    def first_segment(direction: str, sign: int, v: float) -> SweepSegment:
        # two thirds of the first-pass travel before the window, a third in it; half of
        # segment_s at least in each; within max_segment_s and the travel limit
        half = 0.5 * o.segment_s
        lead = max(half, 2.0 * o.segment_travel_rad / (3.0 * v))
        window = max(half, o.segment_travel_rad / (3.0 * v))
        longest = min(o.max_segment_s, o.max_travel_rad / v)
        if lead + window > longest:
            lead, window = (longest * lead / (lead + window), longest * window / (lead + window))
        return SweepSegment(direction, sign, v, scalings.ticks(lead), scalings.ticks(window))

    stribeck = sorted((v for v in o.stribeck_speeds_rad_s if v <= o.max_speed_rad_s),
                      reverse=True)
    linear = sorted(v for v in o.linear_speeds_rad_s if v <= o.max_speed_rad_s)
    if min(first_segment("cw", 1, v).ticks for v in (*stribeck, *linear)) < scalings.ticks(0.1):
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
    plan = [first_segment(d, sign, v) for d, sign, v in order]
    head = plan[0]
    plan.insert(0, SweepSegment(head.direction, head.sign, head.speed_rad_s, scalings.ticks(
        min(SWEEP_RUN_IN_S, o.max_travel_rad / head.speed_rad_s)), 0, measured=False))
    return plan, stribeck


def _sweep_result(latest: dict[tuple[str, float], dict[str, Any]],
                  history: dict[str, list[dict[str, Any]]],
                  relaxation: dict[str, float | None], traces: list[RunTrace], reruns: int
                  ) -> dict[str, Any]:
    """:func:`constant_speed_sweep`'s result from its last round: each unsettled point says
    why it was not run again."""
    for point in latest.values():
        if not point["settled"]:
            point["reason"] += (", at the longest segment allowed" if point.get("longest")
                                else ", no re-run left")
    points = {d: sorted((p for p in latest.values() if p["direction"] == d),
                        key=lambda p: p["reference_rad_s"]) for d in ("cw", "ccw")}
    fits = {d: [p["relaxation_rad"] for p in history[d] if p["relaxation_rad"] is not None]
            for d in history}
    resolved = {d: relaxation[d] if fits[d] else None for d in history}
    return {"points": points, "trace": traces[0], "traces": traces, "rerun_points": reruns,
            "rounds": len(traces) - 1, "relaxation_rad": resolved,
            "relaxation_at_least_rad": {d: None if fits[d] else relaxation[d]
                                        for d in history},
            "relaxation_fits_rad": fits}


@dataclass(frozen=True)
class SweepSegment:
    """One constant-speed segment of a sweep sequence (magnitude ``speed_rad_s``, direction
    ``sign``): ``lead_ticks`` at that speed before its averaging window of ``window_ticks``.
    A run-in (``measured`` False) is not a point."""

    direction: str
    sign: int
    speed_rad_s: float
    lead_ticks: int
    window_ticks: int
    measured: bool = True

    @property
    def ticks(self) -> int:
        return self.lead_ticks + self.window_ticks


SWEEP_RUN_IN_S = 0.5
"""Run-in of every sweep sequence at its first speed (s), before the first point."""
REST_LOG_STEP = math.log(1000.0)
"""A point reached from rest or through a reversal counts as a step of 1000 times in
speed: a contact that rested is far older than its steady state at any sweep speed."""
RERUN_LENGTH_MARGIN = 1.25
"""A re-run's travel before its window (the contact state's part) and its window are
planned for a relaxation length this much longer than the one measured so far: the
estimate moves as points are added, and a re-run that misses the criterion by a few per
cent would be lost..."""
RERUN_BOUND_MARGIN = 2.0
"""...and twice the lower bound where only one is known (a memory longer than every
segment so far): each round then doubles the travel until the relaxation is resolved."""
def _sweep_run(run: Callable[[list[SegmentSpec]], RunTrace], scalings: Scalings,
               o: IdentifyOptions, plan: list[SweepSegment]) -> dict[str, Any]:
    """One sweep sequence: the segments of ``plan`` (the first a run-in, so that no point
    starts from rest: breakaway and a rested contact's memory are not the curve), then
    0.2 s at rest. Returns the trace and each measured segment's point in plan order."""
    segments = [SegmentSpec(SPEED, s.ticks, limited_speed_q31(scalings, o,
                                                              s.sign * s.speed_rad_s))
                for s in plan]
    segments.append(SegmentSpec(SPEED, scalings.ticks(0.2), 0))
    trace = run(segments)
    points = []
    at = 0
    previous: float | None = None  # signed speed of the segment before; None: rest
    reached_from: float | None = None  # ...of the last one at another speed
    carried = 0.0  # travel (rad) at this speed in the segments just before
    for s in plan:
        signed = s.sign * s.speed_rad_s
        if previous is None or not math.isclose(previous, signed):
            reached_from, carried = previous, 0.0
        if s.measured:
            points.append(_sweep_point(trace, at, s, scalings, o, reached_from, carried))
        carried += s.ticks * scalings.period_s * s.speed_rad_s
        at += s.ticks
        previous = signed
    return {"trace": trace, "points": points}


def start_log_step(reached_from_rad_s: float | None, sign: int, speed_rad_s: float) -> float:
    """How far a point's contact state starts from its own steady state, as the step in
    log speed it was reached by: |ln(v_before/v)| from the same direction, REST_LOG_STEP
    from rest or through a reversal."""
    if reached_from_rad_s is None or reached_from_rad_s * sign <= 0.0:
        return REST_LOG_STEP
    return abs(math.log(abs(reached_from_rad_s) / speed_rad_s))


def _sweep_point(trace: RunTrace, at: int, segment: SweepSegment, scalings: Scalings,
                 o: IdentifyOptions, reached_from_rad_s: float | None, carried_rad: float
                 ) -> dict[str, Any]:
    """One point's measured figures from its segment (starting at tick ``at``): the means
    over its window, the window's drift, the travel before the window (``carried_rad`` of
    it in the segments just before at the same speed) and the torque's relaxation. Whether
    it settled is :func:`judge_sweep_point`'s."""
    sign, v = segment.sign, segment.speed_rad_s
    window = slice(at + segment.lead_ticks, at + segment.ticks)
    speeds = trace.measured_rad_s[window] * sign
    torque = trace.command_nm[window] * sign
    averaging = min(scalings.ticks(o.stop_window_s), len(speeds))
    slowest = float(np.min(np.convolve(speeds, np.full(averaging, 1.0 / averaging),
                                       mode="valid")))
    friction = float(np.mean(torque))
    drift, standard_error = torque_settling(torque)
    step = v * scalings.period_s
    whole = slice(at, at + segment.ticks)
    log_step = start_log_step(reached_from_rad_s, sign, v)
    fit = relaxation_fit(trace.command_nm[whole] * sign, trace.measured_rad_s[whole] * sign / v,
                         log_step if carried_rad == 0.0 else math.nan, step,
                         scalings.ticks(RELAXATION_SKIP_S),
                         o.settle_fraction * abs(friction))
    if fit is not None and fit["length_rad"] < v * RELAXATION_MIN_S:
        fit = None
    exact = fit is not None and not fit["at_least"]
    return {
        "direction": segment.direction,
        "speed_rad_s": float(np.mean(speeds)),
        "reference_rad_s": v,
        "friction_nm": friction,
        "torque_std_nm": float(np.std(torque)),
        "min_speed_rad_s": slowest,
        "torque_drift_nm": drift,
        "drift_standard_error_nm": standard_error,
        "reached_from_rad_s": reached_from_rad_s,
        "start_log_step": log_step,
        "lead_travel_rad": carried_rad + segment.lead_ticks * step,
        "window_travel_rad": segment.window_ticks * step,
        "relaxation_rad": fit["length_rad"] if exact else None,
        "relaxation_at_least_rad": fit["length_rad"] if fit and not exact else None,
        "relaxation_fit": fit,
        "duration_ticks": segment.ticks,
        "lead_ticks": segment.lead_ticks,
    }


def residual_factor(window_travel_rad: float, relaxation_rad: float | None) -> float:
    """What multiplies a window's drift (second half's mean minus the first's) to give the
    relaxation its mean still holds, for a torque relaxing as e^(-s/L) over travel s:
    (1 + q)/(2(1 - q)), q = e^(-W/2L) for a window of travel W. Never below 1 (a long
    window's drift is not allowed to excuse more than itself); 1 without a memory."""
    if not relaxation_rad or window_travel_rad <= 0.0:
        return 1.0
    q = math.exp(-window_travel_rad / (2.0 * relaxation_rad))
    return max(1.0, (1.0 + q) / (2.0 * (1.0 - q)))


def judge_sweep_point(point: dict[str, Any], relaxation_rad: float | None,
                      o: IdentifyOptions) -> dict[str, Any]:
    """Sets (and returns) a point's ``settled``, ``steady`` and ``reason`` given its
    direction's measured relaxation length (None: no memory resolved).

    Settled: the contact state had come within ``settle_state_fraction`` of its steady value
    (in log speed) before the window, |ln(v_before/v)|·e^(-lead/L) <= the fraction, and the
    relaxation the window still holds (its drift times :func:`residual_factor`) is within
    ``settle_fraction`` of the mean plus three standard errors. Steady: settled, and slid
    steadily (mean speed, torque spread, never stopped: the options' limits)."""
    v, friction = point["reference_rad_s"], point["friction_nm"]
    needed = (relaxation_rad * math.log(max(point["start_log_step"] / o.settle_state_fraction,
                                            1.0)) if relaxation_rad else 0.0)
    factor = residual_factor(point["window_travel_rad"], relaxation_rad)
    residual = factor * abs(point["torque_drift_nm"])
    tolerance = (o.settle_fraction * abs(friction)
                 + 3.0 * factor * point["drift_standard_error_nm"])
    reasons = []
    if point["lead_travel_rad"] < needed:
        reasons.append(f"memory not caught up ({point['lead_travel_rad'] / relaxation_rad:.1f}"
                       f" of {needed / relaxation_rad:.1f} relaxation lengths before the window)")
    elif residual > tolerance:
        reasons.append(f"torque still relaxing ({residual * 1e3:.2f} mN·m left, "
                       f"{tolerance * 1e3:.2f} allowed)")
    settled = not reasons
    if point["min_speed_rad_s"] <= 0.0:
        reasons.append("the shaft stopped (stick-slip)")
    elif point["torque_std_nm"] > o.steady_torque_spread * abs(friction):
        reasons.append(f"torque swung {point['torque_std_nm'] / abs(friction):.0%} of its "
                       "mean (the loop rings)")
    if abs(point["speed_rad_s"] - v) > o.steady_tolerance * v:
        reasons.append(f"mean speed {point['speed_rad_s'] / v - 1.0:+.0%} off")
    point.update({"lead_needed_rad": needed, "residual_nm": residual,
                  "settle_tolerance_nm": tolerance, "settled": settled,
                  "steady": not reasons, "reason": "; ".join(reasons) or None})
    return point


def _rerun_plan(points: list[dict[str, Any]], relaxation: dict[str, float | None],
                bounded: dict[str, bool], scalings: Scalings, o: IdentifyOptions,
                stribeck: list[float]) -> list[SweepSegment]:
    """The next sequence: each direction's unsettled points that can run longer, stepping
    down in speed after a run-in at that direction's fastest Stribeck speed (where the
    memory forgets quickest), each long enough (:func:`_longer_segment`) from the point
    before it in this sequence. Empty when none can."""
    plan: list[SweepSegment] = []
    for direction, sign in (("cw", 1), ("ccw", -1)):
        todo = sorted((p for p in points if p["direction"] == direction and not p["settled"]),
                      key=lambda p: -p["reference_rad_s"])
        length = relaxation[direction]
        if length is not None and bounded[direction]:  # only a lower bound: twice it
            length *= RERUN_BOUND_MARGIN
        chain: list[SweepSegment] = []
        top = max([*stribeck[:1], todo[0]["reference_rad_s"]]) if todo else 0.0
        before: float | None = None  # the run-in, from rest
        for point in todo:
            if before is None and point["reference_rad_s"] != top:
                before = sign * top
            segment = _longer_segment(point, before, length, scalings, o)
            point["longest"] = segment is None
            if segment is not None:
                chain.append(segment)
                before = sign * point["reference_rad_s"]
        if chain:
            run_in = max(SWEEP_RUN_IN_S, REST_LOG_STEP * (length or 0.0) / top)
            plan.append(SweepSegment(direction, sign, top, scalings.ticks(
                min(run_in, o.max_segment_s, o.max_travel_rad / top)), 0, measured=False))
            plan += chain
    return plan


def _longer_segment(point: dict[str, Any], before_rad_s: float | None,
                    relaxation_rad: float | None,
                    scalings: Scalings, o: IdentifyOptions) -> SweepSegment | None:
    """A re-run of an unsettled point reached from ``before_rad_s`` (signed; None: from rest,
    through the run-in at its own speed), or None if it cannot run longer than it did
    (``max_segment_s``, the travel limit).

    With a relaxation length L: a lead that brings the contact state within
    ``settle_state_fraction`` from this predecessor (planned for RERUN_LENGTH_MARGIN·L), and
    long enough for the torque's whole relaxation (the change its fit saw plus the
    residual) to fall to half the settle fraction (it shrinks by e per L; more if this
    predecessor is a bigger step away), or, if its residual was sound, at least the lead it
    had plus what that residual needs; a window of RERUN_LENGTH_MARGIN·L and at least half
    ``segment_s``. Without one: three times as long (more averaging for a torque that
    swung)."""
    v = point["reference_rad_s"]
    sign = 1 if point["direction"] == "cw" else -1
    step = v * scalings.period_s
    longest = min(scalings.ticks(o.max_segment_s), int(o.max_travel_rad / step))
    half = scalings.ticks(0.5 * o.segment_s)
    if relaxation_rad:
        length = relaxation_rad
        log_step = start_log_step(before_rad_s, sign, v)
        gate = RERUN_LENGTH_MARGIN * length * math.log(max(log_step / o.settle_state_fraction,
                                                           1.0))
        further = math.log(max(log_step / point["start_log_step"], 1.0))  # a bigger step
        target = 0.5 * o.settle_fraction * abs(point["friction_nm"])
        # the torque's whole relaxation: what the segment showed plus what was left
        fit = point["relaxation_fit"]
        relaxing = (fit["change_nm"] if fit else 0.0) + point["residual_nm"]
        lead = max(gate, length * (math.log(max(relaxing, target) / target) + further))
        if point["lead_travel_rad"] >= point["lead_needed_rad"]:  # its residual is sound
            lead = max(lead, point["lead_travel_rad"] + length * (
                math.log(max(point["residual_nm"], target) / target) + further))
        lead_ticks = max(half, math.ceil(lead / step))
        window_ticks = max(half, math.ceil(RERUN_LENGTH_MARGIN * length / step))
    else:
        lead_ticks = window_ticks = 3 * point["duration_ticks"] // 2
    if lead_ticks + window_ticks > longest:
        lead_ticks = longest - window_ticks
    if lead_ticks < half or lead_ticks + window_ticks <= point["duration_ticks"]:
        return None
    return SweepSegment(point["direction"], sign, v, lead_ticks, window_ticks)


def run_through(flags: np.ndarray, k: int) -> int:
    """Length of the run of True in ``flags`` that contains index ``k`` (0 if flags[k] is False)."""
    if not flags[k]:
        return 0
    before = np.flatnonzero(~flags[:k][::-1])
    after = np.flatnonzero(~flags[k:])
    start = k - (int(before[0]) if len(before) else k)
    end = k + (int(after[0]) if len(after) else len(flags) - k)
    return end - start


