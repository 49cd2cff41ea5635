"""Friction identification: the fits on known data, and end-to-end runs on the emulator."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.platform.config import load_platform, platform_from_mapping, reference_platform
from host.identification.identifier import Identifier
from host.identification.memory import relaxation_fit, torque_settling
from host.identification.options import IdentifyOptions, parse_omega_s_pair
from host.identification.presliding import (
    dahl_deflection,
    dahl_fit,
    macroscopic_motion_tick,
    presliding_stiffness,
)
from host.identification.result import Identification
from host.identification.stribeck import (
    fit_both_directions,
    fit_direction,
    fit_line,
    stribeck_by_fit,
    stribeck_by_intersection,
)
from host.identification.sweep import (
    REST_LOG_STEP,
    constant_speed_sweep,
    judge_sweep_point,
    residual_factor,
    run_through,
)
from host.image_builder import build_controller_image
from host.params import ControllerParams, load_params
from host.sequence import Rig, RunTrace
from protocol.image import ControllerImage, FeatureFlag, parse_image
from workbench.cli import main
from workbench.cosim_runner import identify_on_cosim
from workbench.cosim_tuning import ziegler_nichols
from workbench.embedded import EmbeddedEmulator
from workbench.platform_truth import axis_truth, friction_truth, presliding_truth

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive

DATA = Path(__file__).resolve().parents[1] / "data"
TOLERANCE = {"f_max": 0.05, "f_k": 0.05, "m_v": 0.05, "omega_s": 0.25}


def _points(f_max: float, f_k: float, ws: float, mv: float) -> list[dict]:
    speeds = [*np.geomspace(ws / 4, 10 * ws, 12), 0.1, 0.3, 0.6, 1.0]
    return [{"speed_rad_s": float(v), "reference_rad_s": float(v),
             "friction_nm": f_k + (f_max - f_k) * math.exp(-((v / ws) ** 2)) + mv * v}
            for v in speeds]


def test_fits_recover_eq7_parameters_from_exact_points() -> None:
    pts = _points(0.3, 0.1, 0.002, 0.02)
    line = fit_line(pts, 0.08)
    assert line["f_k"] == pytest.approx(0.1, rel=1e-6)
    assert line["m_v"] == pytest.approx(0.02, rel=1e-5)
    assert stribeck_by_intersection(pts, 0.3, line["f_k"], line["m_v"]) == pytest.approx(
        0.002, rel=0.05)
    fit = stribeck_by_fit(pts)
    assert fit["omega_s"] == pytest.approx(0.002, rel=0.02)
    assert fit["f_max"] == pytest.approx(0.3, rel=1e-3)


def _check(result: Identification, truth: dict) -> None:
    for d in ("cw", "ccw"):
        for key, tol in TOLERANCE.items():
            assert getattr(result.friction(d), key) == pytest.approx(truth[d][key], rel=tol), (
                d, key)


@pytest.mark.parametrize("name", ["reference", "low_stribeck", "memory"])
def test_identification_on_the_cosimulation_within_tolerance(
        name: str, reference_params: ControllerParams) -> None:
    """``fcpid identify``'s tests and fits on the co-simulation (the bus carries the same
    values at telemetry resolution): the friction within tolerance, the pre-sliding, the
    memory's slip distance per direction (0.5 and 4 mrad on the memory platform) within
    10 %, and t_yh from macroscopic motion. On the low-Stribeck platform the excess only
    shows below 1 mrad/s, where the 2 mrad memory takes seconds to catch up: cw omega_s was
    not identified while the sweep's points lasted 0.8 s."""
    cfg = (reference_platform() if name == "reference"
           else load_platform(DATA / f"{name}_platform.toml")).with_base("none")
    tuned = ziegler_nichols(reference_params, cfg).params
    factory = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    identified = identify_on_cosim(factory, cfg)
    assert identified.error is None
    _check(identified, friction_truth(cfg))
    assert identified.lambda_j > 0 and identified.f_yh == 0.99
    result = identified.report
    truth_ps = presliding_truth(cfg)
    for d in ("cw", "ccw"):
        ps = result["presliding"][d]
        assert ps["stiffness_nm_per_rad"] == pytest.approx(
            truth_ps[d]["stiffness_nm_per_rad"], rel=0.25)
        assert ps["range_rad"] == pytest.approx(truth_ps[d]["range_rad"], rel=0.25)
        # the shaft crosses the range and creeps before it slides: beyond f_max/stiffness
        assert ps["breakaway_displacement_rad"] > ps["range_rad"]
        assert result["memory_relaxation_rad"][d] == pytest.approx(
            truth_ps[d]["memory_slip_rad"], rel=0.1), d
        stribeck = [p for p in result["_sweep"]["points"][d]
                    if p["reference_rad_s"] < IdentifyOptions().linear_from_rad_s]
        assert all(p["steady"] for p in stribeck), [p["reason"] for p in stribeck]
    # t_yh ends at macroscopic motion, far beyond the ~2 ms an elastic deflection takes to
    # cross the speed threshold
    assert min(run["t_yh_s"] for run in result["details"]["startup"]) > 0.02
    axis = axis_truth(cfg)
    assert result["inertia"]["inertia_kg_m2"] == pytest.approx(axis["inertia_kg_m2"], rel=0.05)
    assert result["gyro"]["bandwidth_hz"] == pytest.approx(axis["gyro_bandwidth_hz"], rel=0.1)
    assert result["gyro"]["delay_samples"] == axis["gyro_delay_samples"]
    assert identified.axis is not None
    assert identified.axis.inertia_kg_m2 == result["inertia"]["inertia_kg_m2"]


def test_cli_identify_asymmetric_platform_contract_and_outputs(tmp_path: Path) -> None:
    out = tmp_path / "out"
    report_path = tmp_path / "report.json"
    image = tmp_path / "identified.fcpimg"
    assert main(["identify", "--platform", str(DATA / "asymmetric_platform.toml"),
                 "--out", str(out), "--json", str(report_path), "--build-image",
                 str(image)]) == 0
    r = json.loads(report_path.read_text())
    for d in ("cw", "ccw"):
        assert set(r[d]) == {"f_max", "f_k", "omega_s", "m_v"}
    assert {"lambda_j", "f_yh", "elapsed_s", "sim_time_s", "truth"} <= set(r)
    _check(Identification.from_report(r), r["truth"])  # the report reads back typed
    for name in ("params.toml", "report.json", "sweep.csv", "friction_speed.png",
                 "breakaway.png"):
        assert (out / name).stat().st_size > 0
    params = load_params(out / "params.toml")
    assert params.ccw.f_max == pytest.approx(r["ccw"]["f_max"])
    assert params.features == FeatureFlag.fcpid()
    assert image.stat().st_size > 0
    # the inertia and the gyro's lag, beside the truth, and in the params' [observer]
    errors = r["axis_errors"]
    assert abs(errors["inertia_percent"]) < 5.0 and abs(errors["gyro_bandwidth_percent"]) < 10.0
    assert errors["gyro_delay_samples"] == 0
    assert r["truth"]["axis"]["inertia_kg_m2"] == pytest.approx(0.011)
    observer = params.observer
    assert observer.inertia_kg_m2 == r["inertia"]["inertia_kg_m2"]
    assert observer.gyro_bandwidth_hz == r["gyro"]["bandwidth_hz"]
    assert observer.gyro_delay_samples == r["gyro"]["delay_samples"]
    assert observer.process_noise == r["observer"]["process_noise"]
    assert observer.derivative_scale == r["observer"]["derivative_scale"]
    assert r["observer"]["process_noise_rule"] == "host.observer_design.choose_observer_tuning"


def test_run_through_counts_the_run_containing_an_index() -> None:
    flags = np.array([False, True, True, False, True, True, True, False])
    assert [run_through(flags, k) for k in range(len(flags))] == [0, 2, 2, 0, 3, 3, 3, 0]
    assert run_through(np.array([True, True]), 1) == 2


def test_breakaway_on_stiff_bristles_ignores_the_spring_back(
        reference_params: ControllerParams) -> None:
    """Stiff bristles (19 µrad at breakaway) behind a slow, delayed gyro: the drive cuts the
    torque at detection and the shaft springs back against the ramp. The breakaway is the
    ramp's torque, within 3 % of f_max both ways, never the rebound after the cut."""
    cfg = platform_from_mapping({"gyro": {"bandwidth_hz": 30.0, "delay_samples": 3},
                                 "presliding": {"stiffness_nm_per_rad": 15000.0}})
    cfg = cfg.with_base("none")
    tuned = ziegler_nichols(reference_params, cfg).params
    image = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    with EmbeddedEmulator(cfg, {1: image}) as emu, emu.client(1) as client:
        ident = Identifier.on_drive(client, IdentifyOptions(repeats=2), rig=Rig(seed=1))
        client.enable()
        for sign, truth in ((1, cfg.friction.cw.f_max), (-1, cfg.friction.ccw.f_max)):
            result = ident.breakaway(sign)
            assert len(result["trials"]) == 2
            assert result["f_max"] == pytest.approx(truth, rel=0.03), sign


class _EchoRunner:
    """Each segment's speed is met exactly, with a torque that encodes the segment's speed, so
    the sweep's bookkeeping (which window belongs to which point) can be checked."""

    def __init__(self, scalings) -> None:
        self.scalings = scalings
        self.segments: list = []

    def run(self, segments: list) -> RunTrace:
        self.segments = segments
        speed = np.concatenate([np.full(s.duration_ticks, self.scalings.speed_from_q31(s.start))
                                for s in segments])
        torque = 0.1 + 0.5 * speed  # signed, like friction
        zeros = np.zeros_like(speed)
        return RunTrace(speed, speed, torque, zeros, self.scalings.period_s)


def test_sweep_steps_down_through_the_stribeck_region_per_direction(
        pid_image: ControllerImage) -> None:
    scalings = pid_image.header.scalings
    runner = _EchoRunner(scalings)
    options = IdentifyOptions()
    sweep = constant_speed_sweep(runner.run, scalings, options)
    points = sweep["points"]
    assert sweep["rerun_points"] == 0  # every torque settled: one sequence
    run_in, *segments, rest = runner.segments
    assert run_in.start == segments[0].start and rest.start == 0  # no point starts from rest
    refs = [scalings.speed_from_q31(s.start) for s in segments]
    n = len(options.stribeck_speeds_rad_s)
    assert refs[:n] == pytest.approx(sorted(options.stribeck_speeds_rad_s, reverse=True),
                                     rel=1e-5)  # cw, stepping down
    assert refs[n:2 * n] == pytest.approx([-v for v in refs[:n]], rel=1e-5)  # then ccw
    linear = refs[2 * n:]
    assert linear[0::2] == pytest.approx(list(options.linear_speeds_rad_s), rel=1e-5)
    assert linear[1::2] == pytest.approx([-v for v in options.linear_speeds_rad_s], rel=1e-5)
    for direction, sign in (("cw", 1), ("ccw", -1)):
        speeds = [p["reference_rad_s"] for p in points[direction]]
        assert speeds == sorted(speeds) and len(speeds) == n + len(linear) // 2
        for p in points[direction]:
            assert p["speed_rad_s"] == pytest.approx(p["reference_rad_s"], rel=1e-5)
            assert p["friction_nm"] == pytest.approx(sign * 0.1 + 0.5 * p["speed_rad_s"],
                                                     rel=1e-5)
            assert p["steady"] and p["torque_std_nm"] < 1e-9


class _SurgingRunner(_EchoRunner):
    """Gyro noise on every segment; at the ``surging`` speeds the shaft stops and surges
    (alternately still and at twice the reference, every 10 ms) around the right mean speed,
    with a steady torque: the mean alone looks like steady sliding."""

    NOISE_RAD_S = 3.5e-5

    def __init__(self, scalings, surging: set[float]) -> None:
        super().__init__(scalings)
        self.surging = surging

    def run(self, segments: list) -> RunTrace:
        trace = super().run(segments)
        speed = trace.measured_rad_s.copy()
        at = 0
        for s in segments:
            v = self.scalings.speed_from_q31(s.start)
            if any(math.isclose(abs(v), u, rel_tol=1e-4) for u in self.surging):
                phase = (np.arange(s.duration_ticks) // 10) % 2
                speed[at:at + s.duration_ticks] = v * 2.0 * phase
            at += s.duration_ticks
        speed += np.random.default_rng(1).normal(0.0, self.NOISE_RAD_S, len(speed))
        return RunTrace(speed, speed, trace.command_nm, trace.feedforward_nm, trace.period_s)


def test_a_point_that_sticks_and_surges_is_not_steady(pid_image: ControllerImage) -> None:
    scalings = pid_image.header.scalings
    options = IdentifyOptions()
    surging = {options.stribeck_speeds_rad_s[3], options.stribeck_speeds_rad_s[6]}
    points = constant_speed_sweep(_SurgingRunner(scalings, surging).run, scalings,
                                  options)["points"]
    for direction in ("cw", "ccw"):
        for p in points[direction]:
            surges = any(math.isclose(p["reference_rad_s"], u, rel_tol=1e-4) for u in surging)
            # the gyro's noise alone (9 % of the slowest reference) never fails a point
            assert p["steady"] is not surges, (direction, p["reference_rad_s"])
            assert p["speed_rad_s"] == pytest.approx(p["reference_rad_s"], rel=0.1)
            assert (p["min_speed_rad_s"] <= 0.0) is surges
            assert p["settled"]  # its torque held: it is the motion that fails
    _, details = fit_direction(points["cw"], {"f_max": 0.3}, options)
    for v in sorted(surging):
        assert f"{v:.2g} rad/s: the shaft stopped (stick-slip)" in details["omega_s_reason"]
    assert "the speed loop stick-slips on this curve" in details["omega_s_reason"]


def _sweep_points(steady: Callable[[float], bool]) -> list[dict]:
    """Table 1 cw sweep points (exact friction); ``steady(v)`` says which Stribeck-region
    points slid steadily, the linear ones all did."""
    options = IdentifyOptions()
    pts = [{"reference_rad_s": v, "speed_rad_s": v, "steady": steady(v),
            "friction_nm": 0.107 + 0.179 * math.exp(-(v / 0.002) ** 2) + 0.025 * v}
           for v in sorted(options.stribeck_speeds_rad_s)]
    return pts + [{"reference_rad_s": v, "speed_rad_s": v, "steady": True,
                   "friction_nm": 0.107 + 0.025 * v} for v in options.linear_speeds_rad_s]


def test_omega_s_needs_steady_points_on_the_stribeck_rise() -> None:
    options = IdentifyOptions()
    friction, _ = fit_direction(_sweep_points(lambda v: True), {"f_max": 0.286}, options)
    assert friction["omega_s"] == pytest.approx(0.002, rel=0.02)
    # Only the flat tail (>= 3.5 omega_s) slid steadily, as on a loop that stick-slips below.
    friction, details = fit_direction(_sweep_points(lambda v: v > 0.007), {"f_max": 0.286},
                                      options)
    assert friction["omega_s"] is None and details["omega_s_method"] is None
    assert details["omega_s_reason"].startswith("not identified: 0 steady sweep point(s)")
    assert "not sliding steadily at 0.0004, 0.00065" in details["omega_s_reason"]
    assert friction["f_k"] == pytest.approx(0.107) and friction["m_v"] == pytest.approx(0.025)
    assert friction["f_max"] == 0.286  # what was measured is kept
    # one point on the rise places it, with f_max from the breakaway
    friction, details = fit_direction(_sweep_points(lambda v: 0.002 < v < 0.003 or v > 0.007),
                                      {"f_max": 0.286}, options)
    assert friction["omega_s"] == pytest.approx(0.002, rel=0.02)


def test_a_given_omega_s_fills_only_what_the_sweep_could_not_identify() -> None:
    unseen = {d: _sweep_points(lambda v: v > 0.007) for d in ("cw", "ccw")}
    seen = {"cw": _sweep_points(lambda v: True), "ccw": unseen["ccw"]}
    breakaways = {d: {"f_max": 0.286} for d in ("cw", "ccw")}
    report = fit_both_directions(unseen, breakaways, IdentifyOptions())
    assert report["error"].startswith("omega_s not identified (cw, ccw)")
    assert "warnings" not in report
    given_options = IdentifyOptions(fallback_omega_s_rad_s=(0.0021, 0.0023))
    report = fit_both_directions(seen, breakaways, given_options)
    assert "error" not in report
    assert report["cw"]["omega_s"] == pytest.approx(0.002, rel=0.02)  # identified: kept
    assert report["details"]["cw"]["omega_s_method"] != "given"
    assert report["ccw"]["omega_s"] == 0.0023 and report["ccw"]["f_k"] == pytest.approx(0.107)
    assert report["details"]["ccw"]["omega_s_method"] == "given"
    assert report["details"]["ccw"]["omega_s_reason"].startswith(
        "given as 0.0023 rad/s; the sweep's was not identified: 0 steady sweep point(s)")
    assert report["warnings"] == ["ccw: omega_s 0.0023 rad/s is given, not identified (the "
                                  "sweep did not see the Stribeck rise)"]


@given(st.floats(1e-6, 10.0), st.floats(1e-6, 10.0))
def test_omega_s_pairs_parse_back(cw: float, ccw: float) -> None:
    assert parse_omega_s_pair(repr(cw)) == (cw, cw)
    assert parse_omega_s_pair(f"{cw!r}, {ccw!r}") == (cw, ccw)


@pytest.mark.parametrize("text", ["", "fast", "0", "-0.002", "0.002,0", "nan", "inf",
                                  "0.001,0.002,0.003", "0.002;0.003"])
def test_bad_omega_s_pairs_are_refused(text: str) -> None:
    with pytest.raises(ValueError, match="omega_s"):
        parse_omega_s_pair(text)


def _unidentifiable(client, options, progress=None, rig=None) -> Identification:
    """What identify returns on a plant whose speed loop stick-slips through the Stribeck
    region (f_max, f_k and m_v measured, the rise never seen), without running it."""
    sweep = _sweep_points(lambda v: v > 0.007)
    report = fit_both_directions({"cw": sweep, "ccw": sweep},
                                 {d: {"f_max": 0.286, "traces": []} for d in ("cw", "ccw")},
                                 options)
    points = [{**p, "torque_std_nm": 0.0, "min_speed_rad_s": 0.0} for p in sweep]
    return Identification.from_report({
        **report, "lambda_j": 0.004, "f_yh": 0.99, "sim_time_s": 1.0, "elapsed_s": 1.0,
        "_sweep": {"points": {"cw": points, "ccw": points}},
        "_breakaway_traces": {d: [RunTrace(*np.zeros((4, 10)), 0.001)] for d in ("cw", "ccw")}})


def test_cli_identify_without_omega_s_writes_the_report_and_no_params(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """The measured report and sweep are written, no params.toml or image, and the exit code
    says it failed."""
    import host.identification.identifier

    monkeypatch.setattr(host.identification.identifier, "identify", _unidentifiable)
    out = tmp_path / "out"
    code = main(["identify", "--out", str(out), "--json", str(tmp_path / "r.json"),
                 "--build-image", str(tmp_path / "x.fcpimg")])
    assert code == 1
    assert "--fallback-omega-s" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["cw"]["omega_s"] is None and "not identified" in report["error"]
    assert report["cw"]["f_k"] == pytest.approx(0.107)
    assert json.loads((tmp_path / "r.json").read_text()) == report
    assert (out / "sweep.csv").stat().st_size > 0 and (out / "friction_speed.png").exists()
    assert not (out / "params.toml").exists() and not (tmp_path / "x.fcpimg").exists()


def test_cli_identify_with_a_given_omega_s_builds_the_image(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    import host.identification.identifier

    monkeypatch.setattr(host.identification.identifier, "identify", _unidentifiable)
    out = tmp_path / "out"
    assert main(["identify", "--out", str(out), "--fallback-omega-s", "0.0021,0.0023",
                 "--build-image", str(tmp_path / "x.fcpimg")]) == 0
    assert "omega_s 0.0023 rad/s is given" in capsys.readouterr().err
    params = load_params(out / "params.toml")
    assert (params.cw.omega_s, params.ccw.omega_s) == (0.0021, 0.0023)
    assert params.ccw.f_k == pytest.approx(0.107)
    image = parse_image((tmp_path / "x.fcpimg").read_bytes())
    assert image.flags == FeatureFlag.fcpid()  # the default preset: the paper's
    assert image.design.presliding_stiffness_cw > 0
    report = json.loads((out / "report.json").read_text())
    assert "error" not in report and len(report["warnings"]) == 2
    assert main(["identify", "--out", str(out), "--fallback-omega-s", "-1"]) == 2
    assert "one or two positive speeds" in capsys.readouterr().err


COUNT_RAD = 2 * math.pi / (1 << 20)


@settings(deadline=None)
@given(st.floats(500.0, 50_000.0), st.floats(0.0, 1.0), st.sampled_from([1, -1]))
def test_presliding_stiffness_from_a_quantised_encoder(stiffness: float, phase: float,
                                                       sign: int) -> None:
    """The slope comes from the instants the count changes, so an encoder whose count the
    whole branch spans only a few times still gives the stiffness: within 2 % from 3 counts,
    wherever in its count the shaft starts, loading or unloading, either direction."""
    peak = 3.5 * COUNT_RAD * stiffness  # 3.5 counts of deflection at the top
    up = np.linspace(0.0, peak, 2000)
    for torque in (up, up[::-1]):
        angle = sign * torque / stiffness + phase * COUNT_RAD
        travel = (np.floor(angle / COUNT_RAD) - math.floor(angle[0] / COUNT_RAD)) * (
            sign * COUNT_RAD)
        result = presliding_stiffness(torque, travel, COUNT_RAD)
        assert result["points"] >= 2
        assert result["stiffness_nm_per_rad"] == pytest.approx(stiffness, rel=0.02)


def test_presliding_stiffness_needs_two_count_changes() -> None:
    torque = np.linspace(0.0, 0.1, 500)
    travel = np.where(torque > 0.05, COUNT_RAD, 0.0)  # one count change only
    assert presliding_stiffness(torque, travel, COUNT_RAD)["stiffness_nm_per_rad"] is None


def test_a_two_point_stiffness_reports_no_residual() -> None:
    """Two count changes inside the fitted span give a slope, but no residual: two points
    always lie on their line."""
    torque = np.linspace(0.0, 0.1, 1000)
    travel = np.where(torque > 0.06, 2 * COUNT_RAD, np.where(torque > 0.03, COUNT_RAD, 0.0))
    result = presliding_stiffness(torque, travel, COUNT_RAD)
    assert result["points"] == 2 and result["stiffness_nm_per_rad"] == pytest.approx(
        0.03 / COUNT_RAD, rel=0.01)
    assert "residual_rms_rad" not in result


@pytest.mark.parametrize("lengths", [0.5, 1.0, 2.0])
def test_a_window_s_drift_extrapolates_to_the_relaxation_it_still_holds(lengths: float) -> None:
    """A torque relaxing as e^(-s/L) over a window of travel W: the drift between its halves
    times residual_factor is the relaxation its mean still holds, for any W up to 2 L."""
    relaxation, ticks = 1e-3, 4000
    travel = np.arange(ticks) * (lengths * relaxation / ticks)
    window = 0.2 + 0.01 * np.exp(-travel / relaxation)
    drift, _ = torque_settling(window)
    factor = residual_factor(lengths * relaxation, relaxation)
    assert -factor * drift == pytest.approx(np.mean(window) - 0.2, rel=0.01)  # decaying
    assert factor >= 1.0
    # a long window's drift excuses no more than itself; without a memory nothing to add
    assert residual_factor(8 * relaxation, relaxation) == 1.0
    assert residual_factor(relaxation, None) == 1.0


def test_a_window_s_drift_is_judged_against_its_own_noise() -> None:
    rng = np.random.default_rng(2)
    flat = 0.2 + rng.normal(0.0, 0.5e-3, 2000)
    drift, standard_error = torque_settling(flat)
    assert abs(drift) <= 3.0 * standard_error
    trend = 0.2 + np.linspace(0.0, 0.01, 2000)  # a trend is not noise
    drift, standard_error = torque_settling(trend)
    assert drift == pytest.approx(0.005, rel=0.01) and standard_error < 1e-4


def _judged(lead_rad: float, relaxation_rad: float | None, log_step: float = math.log(1.6),
            drift_nm: float = 0.0) -> dict:
    """A point that slid steadily at 1 mrad/s, 0.2 N·m, judged with ``relaxation_rad``."""
    point = {"reference_rad_s": 1e-3, "speed_rad_s": 1e-3, "min_speed_rad_s": 8e-4,
             "friction_nm": 0.2, "torque_std_nm": 1e-3, "torque_drift_nm": drift_nm,
             "drift_standard_error_nm": 1e-4, "start_log_step": log_step,
             "lead_travel_rad": lead_rad, "window_travel_rad": 2e-3}
    return judge_sweep_point(point, relaxation_rad, IdentifyOptions())


def test_a_point_settles_only_once_its_memory_has_caught_up() -> None:
    """However flat its torque, a point has not settled before it travelled far enough for
    the contact state to come within 10 % of its steady value from the speed step it was
    reached by: ln(ln 1.6 / 0.1) = 1.55 relaxation lengths, 4.2 from rest."""
    early = _judged(2e-3, 2e-3)
    assert not early["settled"] and not early["steady"]
    assert early["reason"] == ("memory not caught up (1.0 of 1.5 relaxation lengths before "
                               "the window)")
    assert _judged(3.2e-3, 2e-3)["steady"]
    assert not _judged(3.2e-3, 2e-3, log_step=REST_LOG_STEP)["settled"]
    assert _judged(8.5e-3, 2e-3, log_step=REST_LOG_STEP)["settled"]
    assert _judged(2e-3, None)["steady"]  # no memory resolved: no travel asked for
    # a drift of 1 mN·m over a window of one relaxation length leaves about twice that
    relaxing = _judged(4e-3, 2e-3, drift_nm=1e-3)
    assert not relaxing["settled"]
    assert relaxing["residual_nm"] == pytest.approx(residual_factor(2e-3, 2e-3) * 1e-3)
    assert relaxing["reason"].startswith("torque still relaxing (2.04 mN·m left")


def _aging_torque(speed_rad_s: float, start_age_s: float, ticks: int, slip_rad: float,
                  omega_s: float, f_k: float = 0.107, excess: float = 0.179,
                  m_v: float = 0.025, period_s: float = 1e-3) -> tuple[np.ndarray, float]:
    """The emulator's memory law at a held speed: the contact age relaxes over travel,
    a(s) = L/v + (a0 - L/v)·e^(-s/L), the Stribeck excess seen through it (torque, end age)."""
    travel = np.arange(1, ticks + 1) * speed_rad_s * period_s
    age = slip_rad / speed_rad_s + (start_age_s - slip_rad / speed_rad_s) * np.exp(
        -travel / slip_rad)
    torque = f_k + excess * np.exp(-(slip_rad / (age * omega_s)) ** 2) + m_v * speed_rad_s
    return torque, float(age[-1])


@pytest.mark.parametrize("slip", [0.5e-3, 2e-3])
def test_the_relaxation_length_of_speed_steps_across_the_curve(slip: float) -> None:
    """Steps down in speed by 1.6 on the memory law at a held speed, with the reference
    loop's torque noise, from the top of the curve to its tail (v/omega_s 0.2 to 2): one
    fit is within 15 % of the slip distance at most speeds (the curve's inflection can pull
    one off), their median, which is what a direction reports, within 8 %."""
    omega_s = 2e-3
    lengths = []
    for ratio in (0.2, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0):
        v = ratio * omega_s
        ticks = int(min(30.0, max(0.8, 6e-3 / v)) * 1000)
        torque, _ = _aging_torque(v, slip / (1.6 * v), ticks, slip, omega_s)
        torque += np.random.default_rng(1).normal(0.0, 0.85e-3, ticks)
        fit = relaxation_fit(torque, np.ones(ticks), math.log(1.6), v * 1e-3, 50, 1e-3)
        assert fit is not None and not fit["at_least"]
        lengths.append(fit["length_rad"])
    assert sum(abs(x / slip - 1.0) < 0.15 for x in lengths) >= 6, lengths
    assert float(np.median(lengths)) == pytest.approx(slip, rel=0.08)


def test_the_relaxation_length_sees_through_the_speed_loop() -> None:
    """A PI speed loop holds 1 mrad/s against a friction whose memory state relaxes over
    0.5 mrad towards its steady value at the *shaft's* speed. The rising friction slows the
    shaft, the slow shaft ages the contact faster, and the torque relaxes over about a third
    less; with the measured speed the fit finds the slip distance again."""
    slip, v, sensitivity, kp, ki, inertia = 0.5e-3, 1e-3, 0.12, 3.6, 630.0, 0.022
    period, sub, ticks = 1e-3, 10, 3000
    state = -math.log(1.6)
    speed, integral = v, 0.2 + sensitivity * state
    torque, measured = np.empty(ticks), np.empty(ticks)
    for k in range(ticks):
        error = v - speed
        integral += ki * error * period
        command = kp * error + integral
        for _ in range(sub):
            h = period / sub
            friction = 0.2 + sensitivity * state
            speed += h * (command - friction) / inertia
            state -= speed * h / slip * (state + speed / v - 1.0)
        torque[k], measured[k] = command, speed
    with_speed = relaxation_fit(torque, measured / v, math.log(1.6), v * period, 50, 1e-3)
    without = relaxation_fit(torque, np.ones(ticks), math.log(1.6), v * period, 50, 1e-3)
    assert with_speed["length_rad"] == pytest.approx(slip, rel=0.1)
    assert without["length_rad"] < 0.8 * slip


def test_a_flat_torque_shows_no_relaxation_and_a_slow_one_a_lower_bound() -> None:
    ticks, v = 4000, 1e-3
    noise = np.random.default_rng(3).normal(0.0, 0.85e-3, ticks)
    assert relaxation_fit(0.2 + noise, np.ones(ticks), math.log(1.6), v * 1e-3, 50,
                          1e-3) is None
    travel = np.arange(ticks) * v * 1e-3  # 4 mrad of a 40 mrad relaxation
    slow = relaxation_fit(0.2 + 0.05 * (1.0 - np.exp(-travel / 0.04)) + noise, np.ones(ticks),
                          math.log(1.6), v * 1e-3, 50, 1e-3)
    assert slow["at_least"] and slow["length_rad"] == pytest.approx(4e-3, rel=0.01)


class _AgingRunner(_EchoRunner):
    """Every speed held exactly; the friction is the emulator's memory law (2 mrad, from
    a rested, fully aged contact) on the low-Stribeck curve (omega_s 0.5 mrad/s), with the
    reference loop's torque noise. Its excess only shows once the contact is nearly as old
    as its steady age: a short point leaves the torque flat at f_k."""

    SLIP_RAD, OMEGA_S = 2e-3, 5e-4

    def run(self, segments: list) -> RunTrace:
        self.segments = segments
        period = self.scalings.period_s
        age = 30.0 * self.SLIP_RAD / self.OMEGA_S
        speeds, torques = [], []
        for s in segments:
            v = self.scalings.speed_from_q31(s.start)
            speeds.append(np.full(s.duration_ticks, v))
            if v == 0.0:
                age += s.duration_ticks * period
                torques.append(np.zeros(s.duration_ticks))
                continue
            torque, age = _aging_torque(abs(v), age, s.duration_ticks, self.SLIP_RAD,
                                        self.OMEGA_S, period_s=period)
            torques.append(math.copysign(1.0, v) * torque)
        speed = np.concatenate(speeds)
        torque = np.concatenate(torques) + np.random.default_rng(1).normal(
            0.0, 0.85e-3, len(speed))
        return RunTrace(speed, speed, torque, np.zeros_like(speed), period)


@pytest.mark.parametrize("first_travel", [IdentifyOptions().segment_travel_rad, 0.0])
def test_a_friction_with_memory_is_swept_until_its_torque_settled(
        pid_image: ControllerImage, first_travel: float) -> None:
    """On the memory law every Stribeck point ends within 0.6 % of eq 7 and omega_s is
    found, the memory measured; also from a first pass of 0.8 s points (what hid omega_s
    before), whose lagging points are run again, longer: there the memory is first seen as
    a lower bound and the estimate moves as rounds add points, so it takes a round more."""
    scalings = pid_image.header.scalings
    options = IdentifyOptions(segment_travel_rad=first_travel,
                              sweep_rounds=4 if first_travel == 0.0 else 3)
    sweep = constant_speed_sweep(_AgingRunner(scalings).run, scalings, options)
    for direction in ("cw", "ccw"):
        assert sweep["relaxation_rad"][direction] == pytest.approx(2e-3, rel=0.05)
        for p in sweep["points"][direction]:
            v = p["reference_rad_s"]
            eq7 = 0.107 + 0.179 * math.exp(-(v / 5e-4) ** 2) + 0.025 * v
            assert p["steady"], (direction, v, p["reason"])
            assert abs(p["friction_nm"]) == pytest.approx(eq7, rel=0.006), (direction, v)
        friction, _ = fit_direction(sweep["points"][direction], {"f_max": 0.286}, options)
        assert friction["omega_s"] == pytest.approx(5e-4, rel=0.05)
    slow = min(sweep["points"]["cw"], key=lambda p: p["reference_rad_s"])
    if first_travel == 0.0:
        assert sweep["rerun_points"] > 0 and slow["round"] > 0
        assert slow["duration_ticks"] > scalings.ticks(options.segment_s)


def test_the_transition_time_ends_at_macroscopic_motion_not_at_elastic_deflection() -> None:
    """A start-up: the bristles deflect elastically at once (fast enough to cross any speed
    threshold), creep to the range, spring back once, then the shaft slides away. t_yh ends
    when it travels beyond the range and goes on, never at the elastic jump or the one
    excursion beyond the range that springs back."""
    range_rad = 190e-6
    travel = np.zeros(1000)
    travel[10:20] = np.linspace(0.0, 150e-6, 10)  # elastic: 15 µrad per tick
    travel[20:300] = np.linspace(150e-6, 185e-6, 280)  # creep below the range
    travel[300:330] = 200e-6  # beyond it for 30 ticks...
    travel[330:400] = 185e-6  # ...and back
    travel[400:] = 185e-6 + np.arange(600) * 2e-6  # sliding
    k = macroscopic_motion_tick(travel, 5, range_rad, COUNT_RAD)
    assert k is not None and travel[k - 1] <= range_rad < travel[k] and k > 400
    assert macroscopic_motion_tick(travel[:k + 20], 5, range_rad, COUNT_RAD) is None
    assert macroscopic_motion_tick(np.minimum(travel, 180e-6), 5, range_rad, COUNT_RAD) is None


@pytest.mark.parametrize("exponent", [0.3, 1.0, 2.0])
def test_dahl_fit_recovers_the_exponent_and_initial_stiffness(exponent: float) -> None:
    f_c, stiffness = 0.3, 2000.0
    torque = np.linspace(0.0, 0.8 * f_c, 40)
    deflection = 5e-6 + dahl_deflection(torque, f_c, exponent) / stiffness  # an offset
    fit = dahl_fit(torque.tolist(), deflection.tolist(), f_c)
    assert fit["exponent"] == pytest.approx(exponent, abs=0.05)
    assert fit["stiffness_nm_per_rad"] == pytest.approx(stiffness, rel=0.02)
    assert dahl_fit([0.1, 0.2], [1e-4, 2e-4], f_c) is None  # two points say nothing of shape


@pytest.mark.parametrize("keep", [True, False])
def test_identify_keeps_the_params_gains_only_when_asked(tmp_path: Path, monkeypatch,
                                                         keep: bool) -> None:
    """``--keep-gains`` runs the embedded emulator's speed loop with the file's gains (from
    ``fcpid tune -o``); without it identification tunes first, as the demo's drive is tuned."""
    from dataclasses import replace

    import host.identification.identifier
    from host.client import DriveError
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params, params_to_toml

    tuned = replace(load_params(REFERENCE_PARAMS), kp=2.5, ki=300.0, kd=0.01)
    params_file = tmp_path / "tuned.toml"
    params_file.write_text(params_to_toml(tuned, "the gains of a tuning"))
    seen: dict[str, int] = {}

    def drive_gain(client, options, progress=None, rig=None):  # stands in for the tests
        seen["kp_q23"] = client.read_parameter("kp_q23")
        raise DriveError("stopped by the test")

    monkeypatch.setattr(host.identification.identifier, "identify", drive_gain)
    argv = ["identify", "--params", str(params_file), "--out", str(tmp_path / "out")]
    assert main([*argv, "--keep-gains"] if keep else argv) == 1  # the stand-in's error
    file_gain = build_controller_image(tuned).coefficients.kp_q23
    assert (seen["kp_q23"] == file_gain) is keep
