"""What an identification leaves: the params it gives (:func:`identified_params`), and
``fcpid identify``'s files: params TOML, JSON report, sweep CSV, PNG plots."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from host.design import eq10_intercept, stribeck_magnitude
from host.identification.result import AxisFigures, Identification
from host.image_builder import quantized_header
from host.observer_design import choose_observer_tuning
from host.params import (
    ControllerParams,
    ObserverParams,
    ParamsError,
    checked_params,
    params_to_toml,
)
from protocol.image import FrictionParams


def axis_errors(result: Identification) -> dict[str, float | int | None] | None:
    """The identified inertia and gyro lag against the report's ``truth.axis``:
    ``inertia_percent`` and ``gyro_bandwidth_percent`` (identified over truth, minus 1, in
    %; None where not measured), ``gyro_delay_samples`` (identified minus truth). None
    without the truth."""
    truth = result.report.get("truth", {}).get("axis")
    if truth is None:
        return None
    axis = result.axis or AxisFigures(None, None, None)

    def percent(value: float | None, true: float) -> float | None:
        return None if value is None else 100.0 * (value / true - 1.0)

    return {"inertia_percent": percent(axis.inertia_kg_m2, truth["inertia_kg_m2"]),
            "gyro_bandwidth_percent": percent(axis.gyro_bandwidth_hz,
                                              truth["gyro_bandwidth_hz"]),
            "gyro_delay_samples": (None if axis.gyro_delay_samples is None
                                   else axis.gyro_delay_samples - truth["gyro_delay_samples"])}


def public_report(result: Identification) -> dict[str, Any]:
    """The JSON document (drops the raw traces)."""
    return {k: v for k, v in result.report.items() if not k.startswith("_")}


T_YH_MAX_STEP_S = 0.01


def t_yh_max_s(result: Identification, base: ControllerParams) -> float:
    """The static zone's upper clamp for an identified image: the base's, raised (to the next
    10 ms) to cover the longest start-up the identification measured, so the clamp never
    cuts a transition time eq 12 was fitted to."""
    longest = result.t_yh_longest_s
    if longest is None:
        return base.t_yh_max_s
    return max(base.t_yh_max_s, math.ceil(longest / T_YH_MAX_STEP_S - 1e-9) * T_YH_MAX_STEP_S)


def presliding_design(result: Identification, base: ControllerParams
                      ) -> tuple[float, float, float]:
    """(cw stiffness, ccw stiffness in N·m/rad, Dahl exponent) for the pre-sliding
    feed-forward, from the identification's pre-sliding test: per direction the Dahl fit of
    the loading branch (its initial stiffness), the exponent the mean of both directions'
    fits. A direction without a fit takes its linear stiffness; with no fit at all the
    exponent is Dahl's classical 1; with no test at all, ``base``'s values."""
    tests = result.presliding
    if tests is None:
        return (base.presliding_stiffness_cw, base.presliding_stiffness_ccw, base.dahl_exponent)
    stiffness: list[float] = []
    exponents: list[float] = []
    for direction in ("cw", "ccw"):
        test = tests[direction]
        if test.dahl_stiffness_nm_per_rad is not None and test.dahl_exponent is not None:
            stiffness.append(test.dahl_stiffness_nm_per_rad)
            exponents.append(test.dahl_exponent)
        else:
            stiffness.append(test.stiffness_nm_per_rad
                             or getattr(base, f"presliding_stiffness_{direction}"))
    exponent = float(sum(exponents) / len(exponents)) if exponents else 1.0
    return stiffness[0], stiffness[1], exponent


OBSERVER_MEASURED = ("inertia_kg_m2", "gyro_bandwidth_hz", "gyro_delay_samples",
                     "process_noise", "derivative_scale")
"""The ``[observer]`` keys identification sets; the others keep the base file's values."""
OBSERVER_MAX_GYRO_DELAY_SAMPLES = 2
"""The most gyro delay the observer models (params ``observer.gyro_delay_samples``)."""


def observer_design(result: Identification, base: ControllerParams) -> dict[str, Any]:
    """The friction observer's ``[observer]`` figures from an identification: the measured
    inertia, gyro bandwidth and delay, and the process noise that
    :func:`host.observer_design.choose_observer_tuning` (the documented rule) picks for them,
    with the share of kd the observer runs with, from ``base``'s gains, its other observer
    keys and the pre-sliding stiffness of ``base``. A gyro delay beyond
    OBSERVER_MAX_GYRO_DELAY_SAMPLES is modelled as that many samples, the rest folded into
    the lag (tau + (D - max)·T: the same shift at low frequency). What was not measured,
    or a rule that finds no value, keeps ``base``'s figure. Returns the keys of
    OBSERVER_MEASURED, ``process_noise_rule`` (how it was chosen) and ``warnings``."""
    observer = base.observer
    warnings: list[str] = []
    axis = result.axis or AxisFigures(None, None, None)
    if axis.inertia_kg_m2 is not None:
        observer = replace(observer, inertia_kg_m2=axis.inertia_kg_m2)
    else:
        warnings.append(f"observer: inertia not measured, {observer.inertia_kg_m2} kg·m² kept")
    if axis.gyro_bandwidth_hz is None or axis.gyro_delay_samples is None:
        warnings.append(f"observer: gyro lag not measured, {observer.gyro_bandwidth_hz} Hz "
                        f"and {observer.gyro_delay_samples} samples kept")
    else:
        delay = axis.gyro_delay_samples
        measured_hz = axis.gyro_bandwidth_hz
        if axis.gyro_at_limit:
            warnings.append(f"observer: the gyro's fit ended at the edge of what it tried "
                            f"({measured_hz:.4g} Hz, {delay} samples): a bound, not "
                            "a measurement")
        bandwidth = measured_hz
        modelled = min(delay, OBSERVER_MAX_GYRO_DELAY_SAMPLES)
        if delay > modelled:
            tau = 1.0 / (2.0 * math.pi * bandwidth) + (delay - modelled) * base.period_s
            bandwidth = 1.0 / (2.0 * math.pi * tau)
            warnings.append(
                f"observer: the gyro's delay of {delay} samples is beyond the "
                f"{OBSERVER_MAX_GYRO_DELAY_SAMPLES} the observer models; it gets {modelled} and "
                f"a lag of {bandwidth:.4g} Hz for the rest (measured "
                f"{measured_hz:.4g} Hz)")
        observer = replace(observer, gyro_bandwidth_hz=bandwidth, gyro_delay_samples=modelled)
    stiffness_cw, stiffness_ccw, _ = presliding_design(result, base)
    params = replace(base, observer=observer, presliding_stiffness_cw=stiffness_cw,
                     presliding_stiffness_ccw=stiffness_ccw)
    try:
        tuning = choose_observer_tuning(params, quantized_header(params).scalings)
        rule = "host.observer_design.choose_observer_tuning"
        observer = replace(observer, process_noise=tuning.process_noise,
                           derivative_scale=tuning.derivative_scale)
        if tuning.inertia_error < 0.3:
            warnings.append(f"observer: process_noise {tuning.process_noise:g} with "
                            f"{tuning.derivative_scale:g} of kd keeps the loop stable, sliding "
                            f"and stuck, with the inertia {tuning.inertia_error:.0%} off, not "
                            "30 %: the gyro's lag leaves the observer little room on this axis")
    except ParamsError as exc:
        rule = f"kept: {exc}"
        warnings.append(f"observer: process_noise {observer.process_noise:g} and "
                        f"derivative_scale {observer.derivative_scale:g} kept, the rule chose "
                        f"none ({exc})")
    return {**{key: getattr(observer, key) for key in OBSERVER_MEASURED},
            "process_noise_rule": rule, "warnings": warnings}


def identified_observer(result: Identification, base: ControllerParams) -> ObserverParams:
    """``base``'s observer with the figures of the report's ``observer`` (or, without it, of
    :func:`observer_design`); ``base``'s own where the axis was not measured."""
    if result.axis is None:
        return base.observer
    design = result.report.get("observer") or observer_design(result, base)
    return replace(base.observer, **{key: design[key] for key in OBSERVER_MEASURED})


def add_observer_design(result: Identification, base: ControllerParams) -> None:
    """Put :func:`observer_design` into the report as ``observer``, its warnings beside the
    others; nothing for a result without the axis test."""
    if result.axis is None:
        return
    design = observer_design(result, base)
    result.report["observer"] = design
    if design["warnings"]:
        result.report["warnings"] = [*result.warnings, *design["warnings"]]


def identified_params(result: Identification, base: ControllerParams) -> ControllerParams:
    """The params an identification gives, ready to build an image from: identified
    friction, static zone (its upper clamp raised to cover every measured start-up),
    pre-sliding design and the observer's measured figures (:func:`identified_observer`),
    the rest (gains, limits, scalings, the features and the other observer keys) from
    ``base``; checked as a params file is (ParamsError naming the key)."""
    stiffness_cw, stiffness_ccw, exponent = presliding_design(result, base)
    return checked_params(replace(
        base, cw=result.cw.params(), ccw=result.ccw.params(),
        f_yh=result.f_yh, lambda_j=result.lambda_j, t_yh_max_s=t_yh_max_s(result, base),
        presliding_stiffness_cw=stiffness_cw, presliding_stiffness_ccw=stiffness_ccw,
        dahl_exponent=exponent, observer=identified_observer(result, base)))


def identified_toml(params: ControllerParams) -> str:
    """Identified params (:func:`identified_params`) as the params TOML ``fcpid identify``
    writes, for ``fcpid image build``."""
    return params_to_toml(params, "Identified by fcpid identify. Friction: magnitudes, SI "
                                  "units.")


def params_toml(result: Identification, base: ControllerParams) -> str:
    """:func:`identified_toml` of :func:`identified_params`."""
    return identified_toml(identified_params(result, base))


def write_outputs(result: Identification, base: ControllerParams, out_dir: Path
                  ) -> tuple[dict[str, Any], list[Path]]:
    """Write what ``fcpid identify`` leaves in ``out_dir``: ``params.toml`` (only when the
    friction was identified; checked to load as params), ``report.json``, ``sweep.csv`` and the
    plots. The report gets ``axis_errors`` (with a truth) and ``observer``
    (:func:`add_observer_design`, where the axis was measured) first. Returns the report
    document and the files written, ``params.toml`` first."""
    from host.jsonio import write_atomically, write_json

    written = []
    if "truth" in result.report:
        result.report["axis_errors"] = axis_errors(result)
    if "observer" not in result.report:
        add_observer_design(result, base)
    if result.error is None:
        params_path = out_dir / "params.toml"
        write_atomically(params_path, params_toml(result, base))
        written.append(params_path)
    write_sweep_csv(result, out_dir / "sweep.csv")
    plots = write_plots(result, out_dir)
    document = public_report(result)
    write_json(str(out_dir / "report.json"), document)
    return document, [*written, out_dir / "report.json", out_dir / "sweep.csv", *plots]


def write_sweep_csv(result: Identification, path: Path) -> None:
    """The sweep's points, both directions, one row each (SI units)."""
    from host.jsonio import write_atomically

    with io.StringIO(newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["direction", "reference_rad_s", "speed_rad_s", "friction_nm",
                    "torque_std_nm", "min_speed_rad_s", "steady", "settled",
                    "lead_travel_rad", "relaxation_rad", "reason"])
        for direction in ("cw", "ccw"):
            for p in result.report["_sweep"]["points"][direction]:
                w.writerow([direction, p["reference_rad_s"], p["speed_rad_s"],
                            p["friction_nm"], p["torque_std_nm"], p["min_speed_rad_s"],
                            int(p["steady"]), int(p.get("settled", p["steady"])),
                            p.get("lead_travel_rad", ""), p.get("relaxation_rad") or "",
                            p.get("reason") or ""])
        write_atomically(path, fh.getvalue())


def write_plots(result: Identification, out: Path) -> list[Path]:
    """``friction_speed.png`` (the sweep and the fitted curves) and ``breakaway.png`` (each
    breakaway trial) in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for name, plot, size in (("friction_speed.png", _plot_friction_speed, (11, 4.2)),
                             ("breakaway.png", _plot_breakaways, (9, 5.5))):
        fig, axes = plt.subplots(*((1, 2) if plot is _plot_friction_speed else (2, 1)),
                                 figsize=size)
        for ax, direction in zip(axes, ("cw", "ccw"), strict=True):
            plot(ax, result, direction)
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def _plot_friction_speed(ax: Any, result: Identification, direction: str) -> None:
    """One direction's sweep points, the eq 7 curve, the eq 9 and 10 lines and the truth."""
    pts = result.report["_sweep"]["points"][direction]
    steady = [p for p in pts if p["steady"]]
    other = [p for p in pts if not p["steady"]]
    ax.semilogx([p["speed_rad_s"] for p in steady], [p["friction_nm"] for p in steady],
                "o", label="sweep (steady)")
    if other:
        ax.semilogx([max(p["speed_rad_s"], 1e-5) for p in other],
                    [p["friction_nm"] for p in other], "x", label="sweep (not steady)")
    w = np.geomspace(min(p["reference_rad_s"] for p in pts) / 2, 1.2 * max(
        p["reference_rad_s"] for p in pts), 300)
    r = result.friction(direction)
    given = result.report["details"][direction]["omega_s_method"] == "given"
    if r.omega_s is not None:
        ax.semilogx(w, [stribeck_magnitude(r.params(), v) for v in w], "-",
                    label="eq 7, ω_s given" if given else "identified eq 7")
        ax.axvline(r.omega_s, color="grey", lw=0.8)
    ax.semilogx(w, r.f_k + r.m_v * w, "--", label="eq 9 line")
    f_ms = eq10_intercept(r.f_max, r.f_k)
    ax.semilogx(w, f_ms + r.m_v * w, ":", label="eq 10 line")
    if "truth" in result.report:
        t = result.report["truth"][direction]
        truth = FrictionParams(**{k: t[k] for k in ("f_max", "f_k", "omega_s", "m_v")})
        ax.semilogx(w, [stribeck_magnitude(truth, v) for v in w], color="k", lw=0.8,
                    alpha=0.5, label="emulator truth")
    omega_s = "not identified" if r.omega_s is None else f"{r.omega_s:.4g} rad/s"
    if given:
        omega_s += " (given)"
    ax.set_title(f"{direction}: f_max {r.f_max:.4f}, f_k {r.f_k:.4f} N·m, ω_s {omega_s}")
    ax.set_xlabel("speed (rad/s)")
    ax.set_ylabel("friction (N·m)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def _plot_breakaways(ax: Any, result: Identification, direction: str) -> None:
    """One direction's breakaway trials: |torque| and |speed| against time, f_max marked."""
    traces = result.report["_breakaway_traces"][direction]
    for i, trace in enumerate(traces):
        t = np.arange(len(trace.command_nm)) * trace.period_s
        ax.plot(t, np.abs(trace.command_nm), lw=1, label=f"trial {i + 1} torque")
    ax2 = ax.twinx()
    for trace in traces:
        t = np.arange(len(trace.measured_rad_s)) * trace.period_s
        ax2.plot(t, np.abs(trace.measured_rad_s) * 1e3, lw=0.6, alpha=0.6)
    f_max = result.friction(direction).f_max
    ax.axhline(f_max, color="k", ls="--", lw=0.8)
    ax.set_title(f"breakaway {direction}: f_max {f_max:.4f} N·m")
    ax.set_ylabel("|torque| (N·m)")
    ax2.set_ylabel("|speed| (mrad/s)")
    ax.set_xlabel("time (s)")
    ax.legend(fontsize=7, loc="upper left")
