"""Friction identification (paper §3.2): drive-side sequences, evaluated from telemetry.

Every test runs on the drive as a sequencer programme, so nothing depends on host timing.
The host only uploads segments, waits for the sequence to finish and reads the telemetry of
exactly those ticks (tick counters), with the encoder reading each tick used (telemetry D).

The tests, as :class:`Identifier` runs them (the fits are in the modules beside this one):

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
5. **Transition time** (paper §3.1): speed steps from rest; t_yh is the time from the step to
   *macroscopic* motion: the encoder's travel beyond the measured breakaway displacement,
   confirmed by continued motion (it stays beyond for 50 ms and travels on). Elastic
   pre-sliding crosses any speed threshold within milliseconds and is not the end of the
   static zone. u_in is the controller output on the step's first tick. λ_J is the
   least-squares fit of eq 12, t_yh = λ_J/√u_in, in log space (a power law with
   multiplicative scatter); the free exponent is reported beside it. f_yh is set to 0.99,
   so the sigmoid reaches 99 % of f_max at t_yh (a choice, not a measurement).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from host.client import DriveClient, DriveError
from host.identification.axis import (
    AXIS_END_HOLD_S,
    AXIS_HOLD_S,
    AXIS_REST_S,
    AXIS_START_S,
    gyro_lag_fit,
    inertia_fit,
)
from host.identification.options import (
    CONFIRM_DISPLACEMENT_RAD,
    CONFIRM_SAMPLES,
    CONFIRM_TICKS,
    F_YH,
    MOTION_THRESHOLD_RAD_S,
    SPEED,
    TORQUE,
    AxisTestError,
    IdentifyOptions,
    limited_speed_q31,
)
from host.identification.presliding import dahl_fit, macroscopic_motion_tick, presliding_stiffness
from host.identification.result import Identification
from host.identification.stribeck import fit_both_directions
from host.identification.sweep import constant_speed_sweep, run_through
from host.sequence import BusSequenceRunner, Rig, RunTrace
from protocol.image import ImageHeader
from protocol.scaling import Scalings
from protocol.uds import Did, SegmentFlag, SegmentSpec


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
                if run_through(w > 0.5 * MOTION_THRESHOLD_RAD_S, k) >= CONFIRM_SAMPLES:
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

    def report(self, measured: dict[str, Any]) -> Identification:
        """The fits of :meth:`measure`'s results: the typed figures and the JSON-ready report
        (SI units, magnitudes)."""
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
        return Identification.from_report(report)



def identify(client: DriveClient, options: IdentifyOptions | None = None,
             progress: Callable[[str, float], None] | None = None,
             rig: Rig | None = None) -> Identification:
    """The whole identification on a drive: its typed figures and report (SI units,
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
