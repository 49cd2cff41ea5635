"""Friction identification (paper §3.2): drive-side sequences, evaluated from telemetry.

Every test runs on the drive as a sequencer programme, so nothing depends on host timing.
The host only uploads segments, waits for the sequence to finish and reads the telemetry of
exactly those ticks (tick counters), with the encoder reading each tick used (telemetry D).

1. **Breakaway** (f_max, per direction). An open-loop torque ramp stops on the drive at the
   first tick |gyro| exceeds the motion threshold (5e-4 rad/s, 14 sigma of the reference
   gyro's noise; DID 0xFD22). Macroscopic motion is confirmed when the integrated measured
   speed over the next 50 ms exceeds 50 µrad, beyond the pre-sliding range of a bearing, or
   when the speed is beyond half the threshold for 3 consecutive samples through the
   detection (no noise does that at 7 sigma). Both count motion in the direction of the
   applied torque only, and only up to the tick the drive cut the torque: the shaft springs
   back when the torque is cut, and that rebound is neither the breakaway nor in its
   direction. f_max is the torque commanded on the last tick before motion. A coarse fast
   ramp first finds the range; then ``repeats`` slow ramps (0.02 N·m/s) measure, reported as
   mean ± spread. The encoder's travel from rest to that tick is the **breakaway
   displacement**: the pre-sliding range the shaft crosses before it slides.
2. **Pre-sliding** (per direction): a slow torque ramp from zero to 80 % of f_max and back.
   The stiffness is the slope of torque against the encoder angle on the loading branch
   (and, separately, the unloading one). An encoder count quantises the angle, so the fit
   uses the instants the count changes, where the angle is known exactly (a multiple of the
   count), not every sample: two counts of travel already give the slope. ``range_rad`` is
   f_max/stiffness, the deflection of that spring at breakaway; the breakaway displacement
   beside it includes the creep of the last few per cent before sliding.
3. **Constant-speed sweep** in the closed speed loop: log-spaced speeds across the Stribeck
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
4. **Stribeck speed** by two methods: the intersection of eq 10's line f_ms + m_v·w with the
   measured curve (log-linear interpolation), and a direct least-squares fit of eq 7 (grid on
   omega_s, linear in the rest). The one whose eq 7 curve, with the identified f_max, f_k and
   m_v, fits the Stribeck-region points with the smaller RMS residual is used. Neither is
   tried, and omega_s is reported as not identified (the report's ``error``), unless a
   steady point stands a tenth of f_max - f_k above the eq 9 line: a sweep that only slid
   steadily on the flat tail says nothing about where the curve rises.
5. **Transition time** (paper §3.1): speed steps from rest; t_yh is the time from the step to
   *macroscopic* motion: the encoder's travel beyond the measured breakaway displacement,
   confirmed by continued motion (it stays beyond for 50 ms and travels on). Elastic
   pre-sliding crosses any speed threshold within milliseconds and is not the end of the
   static zone. u_in is the controller output on the step's first tick. λ_J is the
   least-squares fit of eq 12, t_yh = λ_J/√u_in, in log space (a power law with
   multiplicative scatter); the free exponent is reported beside it. f_yh is set to 0.99,
   so the sigmoid reaches 99 % of f_max at t_yh (a choice, not a measurement).
6. **Inertia** (what the friction observer's model needs, with the gyro's lag): per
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
7. **Gyro lag**, from the same runs: the gyro as a first-order lag (bandwidth) followed by an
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
   same shift at low frequency), with a warning (:mod:`workbench.identify_report`).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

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
MACRO_CONFIRM_TICKS = 50
"""Macroscopic motion (t_yh) is confirmed when the travel stays beyond the pre-sliding range
for this many ticks and grows meanwhile by MACRO_CONFIRM_GROWTH of the range (at least two
encoder counts)."""
MACRO_CONFIRM_GROWTH = 0.1
F_YH = 0.99
TORQUE, SPEED, DISABLED = int(ControlMode.TORQUE), int(ControlMode.SPEED), int(
    ControlMode.DISABLED)


class AxisTestError(DriveError):
    """The inertia and gyro-lag test (6, 7) could not be judged: the shaft did not slide as
    planned, or the fit found no inertia. The friction identified stands without it; the
    report says why under ``inertia`` and ``gyro``."""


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
    """Shortest sweep segment (s): half of it at least before a point's averaging window,
    half in it."""
    segment_travel_rad: float = 0.006
    """...and the first pass runs each point at least this far (rad): a slow point needs
    travel, not time, for a friction with memory to catch up. 6 mrad is three slip
    distances of a 2 mrad memory; a longer memory shows in the data and is run again
    longer (the first guess only sets how often that happens)."""
    startup_speeds_rad_s: tuple[float, ...] = (0.002, 0.004, 0.008, 0.016)
    presliding_fraction: float = 0.8
    """The pre-sliding test ramps to this fraction of the measured f_max, and back: below
    breakaway, where the bristles hold."""
    presliding_rate_nm_s: float = 0.2
    """...at this rate: quasi-static (the elastic speed rate/stiffness stays far below any
    Stribeck speed), and a 14-bit torque step per 1.2 ms at the reference's scaling."""
    settle_fraction: float = 0.005
    """A sweep point has settled when the relaxation its window's torque still holds (its
    drift, extrapolated with the measured relaxation length) is within this fraction of the
    mean, plus three standard errors..."""
    settle_state_fraction: float = 0.1
    """...and its friction's memory had caught up before the window: the contact state
    within this fraction (in log speed) of its steady value, from the speed step it was
    reached by, at one e-fold per measured relaxation length of travel."""
    max_segment_s: float = 30.0
    """Longest sweep segment (s), re-runs included."""
    sweep_rounds: int = 3
    """Sequences of re-runs at most, after the first pass."""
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
    startup_s: float = 0.8
    """Each start-up step: long enough for the slowest to leave the pre-sliding range (the
    integrator has to reach f_max first) and confirm."""
    fallback_omega_s_rad_s: tuple[float, float] | None = None
    """(cw, ccw) omega_s to use where the sweep cannot identify it, e.g. from a stiffer loop's
    run or the supplier's data; the report marks it "given". None: such a run fails."""
    axis_speeds_rad_s: tuple[float, float] = (0.3, 0.7)
    """The inertia and gyro-lag test's two speeds, low and high (rad/s): far above any
    Stribeck speed, where friction is f_k + m_v·w. Within ``max_speed_rad_s``: both are cut
    in proportion so that the high one is that, the low one never below
    ``linear_from_rad_s``."""
    axis_ramp_s: float = 0.05
    """Each ramp between them (s): 8 rad/s² on the default speeds, steps of acceleration
    at its ends that tell the gyro's lag from its delay..."""
    axis_dwell_s: float = 0.1
    """...and each speed is held this long between them (s), so that a speed loop's ringing
    decays instead of building up from one ramp to the next."""
    axis_cycles: int = 3
    """Steps up and down per direction (fewer when ``max_travel_rad`` asks for it)."""
    gyro_max_delay_samples: int = 5
    """The gyro-lag fit tries delays of 0 to this many samples."""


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


class SequenceRunner(Protocol):
    """What the tests run on: a drive over the bus (:class:`BusSequenceRunner` with the encoder
    column) or the co-simulation (:class:`workbench.cosim_runner.CosimSequenceRunner`)."""

    sim_ticks: int

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace: ...


class Identifier:
    """Runs the tests as sequences on ``runner``, whose traces carry the encoder column, with
    stop-on-motion at MOTION_THRESHOLD_RAD_S; ``rad_per_count``: the encoder's resolution."""

    def __init__(self, runner: SequenceRunner, scalings: Scalings, rad_per_count: float,
                 options: IdentifyOptions,
                 progress: Callable[[str, float], None] | None = None) -> None:
        self.runner = runner
        self.scalings = scalings
        self.period_s = scalings.period_s
        self.rad_per_count = rad_per_count
        self.options = options
        self.progress = progress or (lambda step, fraction: None)

    @classmethod
    def on_drive(cls, client: DriveClient, options: IdentifyOptions,
                 progress: Callable[[str, float], None] | None = None,
                 rig: Rig | None = None) -> Identifier:
        """The tests on a drive (embedded emulator or a real one): its scalings and encoder
        resolution read from it, its motion threshold set."""
        header: ImageHeader = client.image_header()
        runner = BusSequenceRunner(client, rig, encoder=True)
        client.write(Did.MOTION_THRESHOLD, int(header.scalings.speed_to_q31(
            MOTION_THRESHOLD_RAD_S)).to_bytes(4, "big", signed=True))
        counts_per_rev = int.from_bytes(client.read(Did.ENCODER_RESOLUTION), "big")
        return cls(runner, header.scalings, 2.0 * math.pi / counts_per_rev, options, progress)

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

    def travel_rad(self, trace: RunTrace, start: int, sign: int) -> np.ndarray:
        """Encoder travel in direction ``sign`` from tick ``start`` (rad, one per tick)."""
        counts = trace.encoder_counts
        if counts is None:
            raise DriveError("the drive sent no encoder telemetry (telemetry D)")
        return (counts - counts[start]) * (sign * self.rad_per_count)

    def breakaway_trial(self, sign: int, low_nm: float, high_nm: float, rate_nm_s: float
                        ) -> tuple[float | None, float | None, RunTrace]:
        """One ramp: (f_max, the encoder travel from rest to it in rad, the trace); (None,
        None, trace) if no confirmed motion."""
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
            return None, None, trace
        return (float(abs(trace.command_nm[k - 1])), float(self.travel_rad(trace, 0, sign)[k - 1]),
                trace)

    def breakaway(self, sign: int) -> dict[str, Any]:
        o = self.options
        coarse, _, _ = self.breakaway_trial(sign, 0.0, o.max_torque_nm, o.coarse_rate_nm_s)
        if coarse is None:
            raise DriveError(f"no breakaway below {o.max_torque_nm} N·m "
                             f"({'cw' if sign > 0 else 'ccw'})")
        values, displacements, traces = [], [], []
        for _ in range(o.repeats):
            value, displacement, trace = self.breakaway_trial(
                sign, 0.85 * coarse, min(1.3 * coarse, o.max_torque_nm), o.ramp_rate_nm_s)
            traces.append(trace)
            if value is not None:
                values.append(value)
                displacements.append(displacement)
        if not values:
            raise DriveError("no breakaway in the slow ramps")
        return {"f_max": float(np.mean(values)), "spread": float(np.ptp(values)),
                "trials": values, "coarse": coarse,
                "displacement_rad": float(np.mean(displacements)),
                "displacement_trials_rad": displacements, "traces": traces}

    # -- 2. pre-sliding ------------------------------------------------------------------
    def presliding(self, sign: int, f_max: float, breakaway_displacement_rad: float
                   ) -> dict[str, Any]:
        """The slow torque ramp below breakaway and back (see the module docstring)."""
        o = self.options
        peak = o.presliding_fraction * f_max
        rest, ramp = self.scalings.ticks(0.2), self.scalings.ticks(peak / o.presliding_rate_nm_s)
        peak_q = self.torque_q15(sign * peak)
        segments = [SegmentSpec(TORQUE, rest, 0), SegmentSpec(TORQUE, ramp, 0, peak_q),
                    SegmentSpec(TORQUE, rest, peak_q), SegmentSpec(TORQUE, ramp, peak_q, 0),
                    SegmentSpec(TORQUE, rest, 0)]
        trace = self.run(segments)
        travel = self.travel_rad(trace, rest, sign)
        torque = trace.command_nm * sign
        loading = presliding_stiffness(torque[rest:rest + ramp + 1],
                                       travel[rest:rest + ramp + 1], self.rad_per_count)
        down = 2 * rest + ramp
        unloading = presliding_stiffness(torque[down:down + ramp + 1],
                                         travel[down:down + ramp + 1], self.rad_per_count)
        stiffness = loading["stiffness_nm_per_rad"]
        dahl = dahl_fit(loading["torque_nm"], loading["deflection_rad"], f_max)
        return {
            "stiffness_nm_per_rad": stiffness,
            "dahl": dahl,
            "range_rad": f_max / stiffness if stiffness else None,
            "breakaway_displacement_rad": breakaway_displacement_rad,
            "unloading_stiffness_nm_per_rad": unloading["stiffness_nm_per_rad"],
            "residual_deflection_rad": float(travel[-1]),
            "peak_torque_nm": peak,
            "loading": loading, "unloading": unloading,
            "curve": {"torque_nm": [float(t) for t in torque[rest:rest + ramp + 1:10]],
                      "deflection_rad": [float(x) for x in travel[rest:rest + ramp + 1:10]]},
        }

    # -- 3./4. constant-speed sweep and Stribeck speed ---------------------------------
    def sweep(self) -> dict[str, Any]:
        return constant_speed_sweep(self.run, self.scalings, self.options)

    # -- 5. transition time --------------------------------------------------------------
    def startup(self, ranges_rad: dict[int, float]) -> dict[str, Any]:
        """Speed steps from rest; ``ranges_rad`` is the pre-sliding range by direction sign."""
        o = self.options
        n = self.scalings.ticks(o.startup_s)
        rest = self.scalings.ticks(0.3)
        rows, missed = [], []
        for v in o.startup_speeds_rad_s:
            for sign in (1, -1):
                segments = [SegmentSpec(SPEED, rest, 0),
                            SegmentSpec(SPEED, n, self.speed_q31(sign * v)),
                            SegmentSpec(SPEED, rest, 0)]
                trace = self.run(segments)
                k = macroscopic_motion_tick(self.travel_rad(trace, rest, sign), rest,
                                            ranges_rad[sign], self.rad_per_count)
                u_in = abs(float(trace.command_nm[rest]))
                if k is not None and k < rest + n and u_in > 0:
                    rows.append({"speed_rad_s": sign * v, "u_in_nm": u_in,
                                 "t_yh_s": (k - rest) * self.period_s})
                else:
                    missed.append(sign * v)
        if len(rows) < 2:
            raise DriveError(f"no macroscopic motion within {o.startup_s} s of the start-up "
                             f"steps at {', '.join(f'{v:g}' for v in missed)} rad/s")
        u = np.array([r["u_in_nm"] for r in rows])
        # one period is the measurement's resolution: a start-up within it counts as one
        t = np.maximum(np.array([r["t_yh_s"] for r in rows]), self.period_s)
        # eq 12 is a power law, t_yh = lambda_J·u^-1/2, with multiplicative scatter: fit it in
        # log space. A least-squares fit of t against u^-1/2 is dominated by the longest
        # start-up and sets t_yh far above every other measurement; it is reported beside.
        log_lambda = float(np.mean(np.log(t) + 0.5 * np.log(u)))
        residual = np.log(t) - (log_lambda - 0.5 * np.log(u))
        x = u ** -0.5
        exponent = (float(np.polyfit(np.log(u), np.log(t), 1)[0]) if np.ptp(np.log(u)) > 0
                    else None)
        return {"lambda_j": math.exp(log_lambda),
                "lambda_j_linear_fit": float(np.sum(t * x) / np.sum(x * x)),
                "fit": "least squares of log t_yh = log lambda_J - log(u_in)/2",
                "log_rms": float(np.sqrt(np.mean(residual ** 2))),
                "free_exponent": exponent, "runs": rows,
                "no_macroscopic_motion_rad_s": missed,
                "t_yh_longest_s": float(np.max(t))}

    # -- 6./7. inertia and gyro lag -----------------------------------------------------
    def axis_plan(self) -> tuple[float, float, int]:
        """The inertia test's speed steps within the options' limits: (low, high speed in
        rad/s, steps up and down per direction)."""
        o = self.options
        low, high = o.axis_speeds_rad_s
        cut = min(1.0, o.max_speed_rad_s / high)
        low, high = max(cut * low, o.linear_from_rad_s), cut * high
        if low >= 0.8 * high:
            raise DriveError(f"--max-speed {o.max_speed_rad_s} rad/s leaves no speed steps "
                             f"above {o.linear_from_rad_s} rad/s for the inertia test")
        # travel at the low speed (ramps from and to rest count half) and per step up and down
        fixed = low * (AXIS_START_S + AXIS_HOLD_S + AXIS_END_HOLD_S)
        per_cycle = (o.axis_ramp_s + o.axis_dwell_s) * (low + high)
        cycles = min(o.axis_cycles, math.floor((o.max_travel_rad - fixed) / per_cycle))
        if cycles < 1:
            raise DriveError(f"--max-travel {o.max_travel_rad} rad is too short for the "
                             f"inertia test's speed steps ({fixed + per_cycle:.3g} rad)")
        return low, high, cycles

    def axis_motion(self, sign: int) -> dict[str, Any]:
        """One direction's speed steps in the closed speed loop (module docstring, test 6):
        its ``trace``, the encoder's ``angle_rad`` from the start (signed), the ``window`` of
        ticks, sliding between the two speeds, the inertia is fitted on, and the shaft's
        slowest speed in it (``slowest_rad_s``, over ``stop_window_s``, from the encoder)."""
        o = self.options
        low, high, cycles = self.axis_plan()
        start, hold, ramp, dwell, end = (self.scalings.ticks(t) for t in (
            AXIS_START_S, AXIS_HOLD_S, o.axis_ramp_s, o.axis_dwell_s, AXIS_END_HOLD_S))
        low_q, high_q = self.speed_q31(sign * low), self.speed_q31(sign * high)
        segments = [SegmentSpec(SPEED, start, 0, low_q), SegmentSpec(SPEED, hold, low_q)]
        for _ in range(cycles):
            segments += [SegmentSpec(SPEED, ramp, low_q, high_q), SegmentSpec(SPEED, dwell, high_q),
                         SegmentSpec(SPEED, ramp, high_q, low_q), SegmentSpec(SPEED, dwell, low_q)]
        segments += [SegmentSpec(SPEED, end, low_q), SegmentSpec(SPEED, start, low_q, 0),
                     SegmentSpec(SPEED, self.scalings.ticks(AXIS_REST_S), 0)]
        trace = self.run(segments)
        window = slice(start, start + hold + 2 * cycles * (ramp + dwell) + end)
        angle = self.travel_rad(trace, 0, 1)
        # the shaft's own speed (the gyro lags it), averaged over a few ticks
        averaging = self.scalings.ticks(o.stop_window_s)
        inside = angle[window.start:window.stop + averaging] * sign
        slowest = float(np.min(inside[averaging:] - inside[:-averaging])) / (
            averaging * self.period_s)
        return {"trace": trace, "angle_rad": angle, "window": window,
                "low_rad_s": low, "high_rad_s": high, "steps": cycles,
                "slowest_rad_s": slowest}

    def inertia(self, motions: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """Test 6 on :meth:`axis_motion`'s runs by direction: each direction's
        :func:`inertia_fit`, and their mean as ``inertia_kg_m2``. A run whose shaft slowed
        below ``linear_from_rad_s`` in its window (friction there is not f_k + m_v·w: a
        speed loop that rings) is left out, and ``left_out`` says why; AxisTestError if
        every run is, or a fit found no positive inertia."""
        limit = self.options.linear_from_rad_s
        left_out = {d: (f"the shaft slowed to {m['slowest_rad_s']:.3g} rad/s, below the "
                        f"{limit} rad/s where friction is f_k + m_v·w (a speed loop that "
                        "rings)")
                    for d, m in motions.items() if m["slowest_rad_s"] < limit}
        fits = {d: inertia_fit(m["angle_rad"], m["trace"].command_nm, self.period_s,
                               m["window"]) for d, m in motions.items() if d not in left_out}
        if not fits:
            raise AxisTestError("the inertia test's runs did not slide steadily: "
                                + "; ".join(f"{d}: {why}" for d, why in left_out.items()))
        values = [f["inertia_kg_m2"] for f in fits.values()]
        if not all(v is not None and v > 0.0 for v in values):
            raise AxisTestError("the inertia test found no positive inertia: the torque did not "
                                "explain the encoder's motion")
        return {"inertia_kg_m2": float(np.mean(values)), "spread_kg_m2": float(np.ptp(values)),
                **fits, "left_out": left_out}

    def gyro_lag(self, motions: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """Test 7 on :meth:`axis_motion`'s runs: :func:`gyro_lag_fit` over all of them."""
        return gyro_lag_fit([(m["angle_rad"], m["trace"].measured_rad_s)
                             for m in motions.values()], self.period_s,
                            self.options.gyro_max_delay_samples)

    def axis(self) -> dict[str, Any]:
        """Tests 6 and 7: the speed steps both ways, the inertia and the gyro's lag
        (``inertia``, ``gyro``) and the runs (``motions``). An inertia the runs cannot give
        (:class:`AxisTestError`) is ``inertia`` = {"error": why}: the gyro's lag needs
        motion, not sliding."""
        motions = {d: self.axis_motion(sign) for d, sign in (("cw", 1), ("ccw", -1))}
        try:
            inertia = self.inertia(motions)
        except AxisTestError as exc:
            inertia = {"error": str(exc)}
        return {"inertia": inertia, "gyro": self.gyro_lag(motions), "motions": motions}

    # -- the whole identification ------------------------------------------------------
    def measure(self) -> dict[str, Any]:
        """Every test, in order (the axis must be enabled): the raw results for
        :meth:`report`."""
        start = time.monotonic()
        directions = (("cw", 1), ("ccw", -1))
        steps = 8
        breakaways, presliding = {}, {}
        for i, (direction, sign) in enumerate(directions):
            self.progress(f"breakaway {direction}", i / steps)
            breakaways[direction] = self.breakaway(sign)
        for i, (direction, sign) in enumerate(directions):
            self.progress(f"pre-sliding {direction}", (2 + i) / steps)
            presliding[direction] = self.presliding(sign, breakaways[direction]["f_max"],
                                                    breakaways[direction]["displacement_rad"])
        self.progress("constant-speed sweep", 4 / steps)
        sweep = self.sweep()
        self.progress("start-up transition time", 5 / steps)
        startup = self.startup({sign: presliding[direction]["breakaway_displacement_rad"]
                                for direction, sign in directions})
        self.progress("inertia and gyro lag", 6 / steps)
        axis = self.axis()
        return {"breakaways": breakaways, "presliding": presliding, "sweep": sweep,
                "startup": startup, "axis": axis, "start": start}

    def report(self, measured: dict[str, Any]) -> dict[str, Any]:
        """The fits of :meth:`measure`'s results: the JSON-ready report (SI units,
        magnitudes)."""
        o = self.options
        results, presliding = measured["breakaways"], measured["presliding"]
        sweep, startup = measured["sweep"], measured["startup"]
        directions = ("cw", "ccw")
        self.progress("fitting", 7 / 8)
        report: dict[str, Any] = {"details": {}}
        report.update(fit_both_directions(sweep["points"], results, o))
        report["presliding"] = {d: {k: v for k, v in presliding[d].items()
                                    if k not in ("loading", "unloading", "curve")}
                                for d in directions}
        report["memory_relaxation_rad"] = sweep["relaxation_rad"]
        report["lambda_j"] = startup["lambda_j"]
        report["t_yh_longest_s"] = startup["t_yh_longest_s"]
        report["details"]["lambda_j_fit"] = {k: startup[k] for k in (
            "fit", "log_rms", "lambda_j_linear_fit", "free_exponent",
            "no_macroscopic_motion_rad_s")}
        report["f_yh"] = F_YH
        axis = measured["axis"]
        report["inertia"], report["gyro"] = axis["inertia"], axis["gyro"]
        if "error" in axis["inertia"]:
            report.setdefault("warnings", []).append(
                f"inertia not measured: {axis['inertia']['error']}")
        for direction, why in axis["inertia"].get("left_out", {}).items():
            report.setdefault("warnings", []).append(
                f"inertia: the {direction} run is left out ({why})")
        report["details"]["axis_test"] = {d: {k: m[k] for k in (
            "low_rad_s", "high_rad_s", "steps", "slowest_rad_s")}
            for d, m in axis["motions"].items()}
        report["details"]["startup"] = startup["runs"]
        report["details"]["sweep_reruns"] = sweep["rerun_points"]
        report["details"]["sweep_rounds"] = sweep["rounds"]
        report["details"]["memory_relaxation_fits_rad"] = sweep["relaxation_fits_rad"]
        report["details"]["memory_relaxation_at_least_rad"] = sweep["relaxation_at_least_rad"]
        for d in directions:
            report["details"][d]["presliding"] = {k: presliding[d][k] for k in (
                "loading", "unloading", "curve")}
        report["sim_time_s"] = self.sim_ticks * self.period_s
        report["elapsed_s"] = time.monotonic() - measured["start"]
        report["_sweep"] = sweep
        report["_breakaway_traces"] = {d: results[d]["traces"] for d in directions}
        self.progress("done", 1.0)
        return report


def macroscopic_motion_tick(travel_rad: np.ndarray, start: int, range_rad: float,
                            count_rad: float) -> int | None:
    """First tick from ``start`` at which the shaft has travelled beyond ``range_rad`` (the
    pre-sliding range; ``travel_rad`` counts in the direction of motion) and goes on: it stays
    beyond for MACRO_CONFIRM_TICKS and travels MACRO_CONFIRM_GROWTH of the range further (at
    least two encoder counts) meanwhile. None if it never does."""
    growth = max(MACRO_CONFIRM_GROWTH * range_rad, 2.0 * count_rad)
    beyond = travel_rad > range_rad
    for k in np.flatnonzero(beyond[start:]) + start:
        end = k + MACRO_CONFIRM_TICKS
        if end >= len(travel_rad):
            return None
        if beyond[k:end + 1].all() and travel_rad[end] - travel_rad[k] >= growth:
            return int(k)
    return None


def presliding_stiffness(torque_nm: np.ndarray, travel_rad: np.ndarray, count_rad: float
                         ) -> dict[str, Any]:
    """Stiffness (N·m/rad) of one monotonic branch of a slow torque ramp.

    A quantised encoder knows the angle exactly only where its count changes: there the angle
    crossed a count boundary. Each change to a count not seen before on this branch gives one
    (torque, count) point, the torque taken halfway between the two ticks; a least-squares line
    through those between 5 % and 95 % of the branch's torque span gives the slope. Where in
    its count the shaft started, and which boundary a change marks in each direction, is an
    offset common to every point of the branch: it drops out of the slope.
    ``stiffness_nm_per_rad`` is None with fewer than two such points."""
    direction = 1 if torque_nm[-1] > torque_nm[0] else -1  # loading or unloading
    counts = np.rint(travel_rad / count_rad).astype(np.int64)
    extreme = np.maximum.accumulate(counts * direction)
    changes = np.flatnonzero(extreme[1:] > extreme[:-1]) + 1  # a count not seen before
    t = 0.5 * (torque_nm[changes - 1] + torque_nm[changes])
    x = counts[changes] * count_rad
    lo, hi = sorted((float(torque_nm[0]), float(torque_nm[-1])))
    span = hi - lo
    used = (t >= lo + 0.05 * span) & (t <= lo + 0.95 * span)
    t, x = t[used], x[used]
    out: dict[str, Any] = {"points": len(t), "stiffness_nm_per_rad": None,
                           "torque_nm": t.tolist(), "deflection_rad": x.tolist()}
    if len(t) >= 2:
        line = np.polyfit(t, x, 1)  # rad per N·m, rad
        if line[0] > 0:
            out["stiffness_nm_per_rad"] = 1.0 / float(line[0])
            if len(t) > 2:  # two points always lie on their line: no residual to report
                out["residual_rms_rad"] = float(np.std(x - np.polyval(line, t)))
    return out


DAHL_EXPONENTS = np.round(np.arange(0.1, 4.0001, 0.05), 2)
"""Exponents tried by :func:`dahl_fit` (the image's range, 0.05 apart)."""


def dahl_deflection(torque_nm: np.ndarray, f_c: float, exponent: float) -> np.ndarray:
    """Deflection per unit compliance of Dahl's law from rest, dF/dx = k·(1 - F/F_c)^i, at the
    torques given (below F_c): x·k = F_c/(1-i)·(1 - (1 - F/F_c)^(1-i)), or -F_c·ln(1 - F/F_c)
    for i = 1 (rad·N·m/rad)."""
    u = np.clip(torque_nm / f_c, 0.0, 1.0 - 1e-9)
    if abs(exponent - 1.0) < 1e-9:
        return -f_c * np.log1p(-u)
    return f_c / (1.0 - exponent) * (1.0 - (1.0 - u) ** (1.0 - exponent))


def dahl_fit(torque_nm: list[float], deflection_rad: list[float], f_c: float
             ) -> dict[str, float] | None:
    """Dahl's law fitted to a loading branch from rest (the count-change points of
    :func:`presliding_stiffness`): for each exponent of DAHL_EXPONENTS, least squares of the
    deflection as an offset plus the compliance 1/k times :func:`dahl_deflection` (both linear),
    and the exponent with the smallest residual. None with fewer than three points."""
    t, x = np.asarray(torque_nm), np.asarray(deflection_rad)
    if len(t) < 3 or f_c <= 0:
        return None
    best = None
    for exponent in DAHL_EXPONENTS:
        a = np.column_stack([np.ones_like(t), dahl_deflection(t, f_c, float(exponent))])
        coef, *_ = np.linalg.lstsq(a, x, rcond=None)
        if coef[1] <= 0:
            continue
        rms = float(np.sqrt(np.mean((x - a @ coef) ** 2)))
        if best is None or rms < best[0]:
            best = (rms, float(exponent), 1.0 / float(coef[1]))
    if best is None:
        return None
    return {"exponent": best[1], "stiffness_nm_per_rad": best[2], "residual_rms_rad": best[0]}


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
SETTLE_BLOCKS = 8
"""A point's window is cut into this many blocks to estimate the noise of its torque mean."""
RERUN_LENGTH_MARGIN = 1.25
"""A re-run's travel before its window (the contact state's part) and its window are
planned for a relaxation length this much longer than the one measured so far: the
estimate moves as points are added, and a re-run that misses the criterion by a few per
cent would be lost..."""
RERUN_BOUND_MARGIN = 2.0
"""...and twice the lower bound where only one is known (a memory longer than every
segment so far): each round then doubles the travel until the relaxation is resolved."""
RELAXATION_SKIP_S = 0.05
"""The relaxation fit skips each segment's first 50 ms: the speed loop's own step response
(a few milliseconds at the reference's 76 Hz loop), not the friction's memory."""
RELAXATION_MIN_S = 0.1
"""...and accepts only relaxations slower than this at the point's speed (length/speed, s):
twice the skipped start, so what it fitted is not the tail of the loop's transient."""
RELAXATION_SAMPLES = 400
"""The fit runs on block means of the torque, at most this many per segment."""
RELAXATION_FIT_FROM = 0.5
"""...from this many fitted lengths into the segment (refitted until that holds): the
first, most non-linear part of a large step is left out."""
RELAXATION_GRID = np.geomspace(0.01, 3.0, 120)
"""Relaxation lengths tried, as fractions of the fitted travel."""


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


def torque_settling(torque_nm: np.ndarray) -> tuple[float, float]:
    """A window's torque drift and its noise: (the mean of the window's second half minus
    that of its first, the standard error of that difference), both N·m. The error comes
    from the scatter of SETTLE_BLOCKS block means about their straight line, so that a trend
    does not pass for noise; (0, inf) for a window too short to tell."""
    n = len(torque_nm) // SETTLE_BLOCKS * SETTLE_BLOCKS
    if n < SETTLE_BLOCKS:
        return 0.0, math.inf
    blocks = torque_nm[len(torque_nm) - n:].reshape(SETTLE_BLOCKS, -1).mean(axis=1)
    x = np.arange(SETTLE_BLOCKS)
    residual = blocks - np.polyval(np.polyfit(x, blocks, 1), x)
    block_sd = float(np.sqrt(np.sum(residual ** 2) / (SETTLE_BLOCKS - 2)))
    half = SETTLE_BLOCKS // 2
    drift = float(np.mean(blocks[half:]) - np.mean(blocks[:half]))
    return drift, block_sd * math.sqrt(2.0 / half)


def relaxation_fit(torque_nm: np.ndarray, speed_ratio: np.ndarray, log_step: float,
                   travel_per_tick_rad: float, skip_ticks: int, relevant_nm: float
                   ) -> dict[str, float] | None:
    """The relaxation length (rad) of one segment's torque, or None if it shows none.

    The model is a first-order memory: a state x (in log speed) that relaxes over travel s,
    with length L, towards its steady value at the *measured* speed, dx/ds = -(x + r - 1)/L
    where r is ``speed_ratio`` (measured over reference speed, tick by tick), starting at
    x(0) = -``log_step`` (the speed step the segment was reached by, from a settled
    state), and a torque smooth in it: F = F_inf + S·x + B·x² (least squares: grid on L,
    linear in the rest; block means after ``skip_ticks``). Any smooth such memory relaxes
    so, whatever its law. The measured speed matters: a friction that rises as the contact
    ages slows the shaft until the speed loop catches up, and the slower shaft ages its
    contact faster, so that in closed loop the torque relaxes over less than L (by about
    S over the loop's integral gain). Accepted when the fitted change is both relevant (at
    least ``relevant_nm``) and ten times the scatter of the residual's block means, and the
    length is not at the grid's short end; a length beyond the segment's travel is
    reported as that travel with ``at_least`` set: a memory longer than the segment, still
    relaxing at its end."""
    if travel_per_tick_rad <= 0.0 or not math.isfinite(log_step) or log_step <= 0.0:
        return None
    block = max(1, len(torque_nm) // RELAXATION_SAMPLES)
    n = len(torque_nm) // block
    first = -(-skip_ticks // block)
    if n - first < 4 * SETTLE_BLOCKS:
        return None
    means = torque_nm[:n * block].reshape(n, block).mean(axis=1)
    slip = speed_ratio[:n * block].reshape(n, block).mean(axis=1) - 1.0
    step = block * travel_per_tick_rad
    span = n * step
    lengths = RELAXATION_GRID * span
    q = np.exp(-step / lengths)
    state = np.empty((len(lengths), n))
    state[:, 0] = -log_step * np.sqrt(q)  # at the first block's middle
    for k in range(1, n):  # exact for a speed held over each block, vectorised over L
        state[:, k] = q * state[:, k - 1] - (1.0 - q) * slip[k - 1]
    start = first
    for _ in range(5):
        f = means[start:]
        costs, fits = [], []
        for k in range(len(lengths)):
            x = state[k, start:]
            a = np.column_stack([np.ones_like(x), x, x * x])
            coef, *_ = np.linalg.lstsq(a, f, rcond=None)
            costs.append(float(np.sum((f - a @ coef) ** 2)))
            fits.append((coef, a))
        k = int(np.argmin(costs))
        coef, a = fits[k]
        length = float(lengths[k])
        if k > len(lengths) - 3 or length > span:
            break  # longer than the segment: fitted from its start, a lower bound
        if 0 < k < len(lengths) - 1:  # the vertex of a parabola through the three, in log L
            c0, c1, c2 = costs[k - 1:k + 2]
            curvature = c0 - 2.0 * c1 + c2
            if curvature > 0.0:
                ratio = float(lengths[k + 1] / lengths[k])
                length *= ratio ** (0.5 * (c0 - c2) / curvature)
        moved = max(first, int(RELAXATION_FIT_FROM * length / step))
        if moved > n // 2:
            return None
        if moved == start:
            break
        start = moved
    if k < 2:
        return None
    bound = k > len(lengths) - 3 or length > span
    model = a @ coef
    m = len(f) // SETTLE_BLOCKS * SETTLE_BLOCKS
    scatter = float(np.std((f - model)[len(f) - m:].reshape(SETTLE_BLOCKS, -1).mean(axis=1)))
    change = abs(float(model[0] - model[-1]))
    if change < max(relevant_nm, 10.0 * scatter):
        return None
    return {"length_rad": span if bound else length, "at_least": bound, "change_nm": change,
            "scatter_nm": scatter, "sensitivity_nm": float(coef[1])}


def relaxation_length(points: list[dict[str, Any]]) -> float | None:
    """A direction's relaxation length (rad): the median of its points' fitted lengths; if
    none was resolved, the median of the lower bounds (points still relaxing at the end
    of their segment: the memory is at least that long); None if neither (no memory
    resolved: shorter than the loop's own transient, or no point whose torque depends on
    it)."""
    for key in ("relaxation_rad", "relaxation_at_least_rad"):
        lengths = [p[key] for p in points if p[key] is not None]
        if lengths:
            return float(np.median(lengths))
    return None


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
        details["omega_s_reason"] = (
            f"not identified: {len(risen)} steady sweep point(s) above the eq 9 line by "
            f"{o.rise_fraction:.0%} of f_max - f_k, {o.min_rise_points} needed, so the "
            f"Stribeck rise was not seen; {_unsteady_summary(points)}")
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


def _unsteady_summary(points: list[dict[str, Any]]) -> str:
    """Why the sweep points that were left out of the fits were, in a sentence."""
    unsteady = [p for p in points if not p["steady"]]
    if not unsteady:
        return "every point slid steadily: omega_s may lie below the slowest sweep speed"
    speeds = ", ".join(f"{p['reference_rad_s']:.2g}" for p in unsteady)
    reasons = [f"{p['reference_rad_s']:.2g} rad/s: {p['reason']}" for p in unsteady
               if p.get("reason")]
    text = f"not sliding steadily at {speeds} rad/s"
    if not reasons:
        return text + " (the speed loop stick-slips or rings there)"
    text += f" ({'; '.join(reasons)})"
    if any("stick-slip" in r for r in reasons):
        text += ("; the speed loop stick-slips on this curve: a stiffer loop, or a given "
                 "omega_s")
    return text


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


# -- 6./7. inertia and gyro lag: the fits ------------------------------------------------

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


def identify(client: DriveClient, options: IdentifyOptions | None = None,
             progress: Callable[[str, float], None] | None = None,
             rig: Rig | None = None) -> dict[str, Any]:
    """The whole identification on a drive; returns the JSON-ready result (SI units,
    magnitudes). With ``rig`` (the emulator) every test starts from a restarted axis:
    reproducible. The co-simulation's is :func:`workbench.cosim_runner.identify_on_cosim`."""
    ident = Identifier.on_drive(client, options or IdentifyOptions(), progress, rig)
    client.enable()
    try:
        measured = ident.measure()
    finally:
        try:
            client.disable()
            ident.runner.close()
        except DriveError:
            pass
    return ident.report(measured)
