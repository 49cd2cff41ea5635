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

from firmware_sim.platform.config import platform_from_mapping, reference_platform
from host.cli import main
from host.embedded import EmbeddedEmulator
from host.identify import (
    Identifier,
    IdentifyOptions,
    _run_through,
    constant_speed_sweep,
    dahl_deflection,
    dahl_fit,
    fit_both_directions,
    fit_direction,
    fit_line,
    identify,
    macroscopic_motion_tick,
    parse_omega_s_pair,
    presliding_stiffness,
    stribeck_by_fit,
    stribeck_by_intersection,
    torque_settling,
)
from host.identify_report import presliding_truth
from host.image_builder import build_controller_image
from host.params import ControllerParams, load_params
from host.sequence import Rig, RunTrace
from host.tuning import ziegler_nichols
from protocol.image import ControllerImage, FeatureFlag, parse_image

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


def _check(result: dict, truth: dict) -> None:
    for d in ("cw", "ccw"):
        for key, tol in TOLERANCE.items():
            assert result[d][key] == pytest.approx(truth[d][key], rel=tol), (d, key)


def test_reference_platform_within_tolerance(reference_params: ControllerParams) -> None:
    cfg = reference_platform().with_base("none")
    tuned = ziegler_nichols(reference_params, cfg).params
    image = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    with EmbeddedEmulator(cfg, {1: image}) as emu, emu.client(1) as client:
        result = identify(client)
    truth = {d: vars(getattr(cfg.friction, d)) for d in ("cw", "ccw")}
    _check(result, truth)
    assert result["lambda_j"] > 0 and result["f_yh"] == 0.99
    assert result["sim_time_s"] > 30
    truth_ps = presliding_truth(cfg)
    for d in ("cw", "ccw"):
        ps = result["presliding"][d]
        assert ps["stiffness_nm_per_rad"] == pytest.approx(
            truth_ps[d]["stiffness_nm_per_rad"], rel=0.25)
        assert ps["range_rad"] == pytest.approx(truth_ps[d]["range_rad"], rel=0.25)
        # the shaft crosses the range and creeps before it slides: beyond f_max/stiffness
        assert ps["breakaway_displacement_rad"] > ps["range_rad"]
        assert result["memory_relaxation_rad"][d] == pytest.approx(
            cfg.memory.slip_distance_cw_rad, rel=0.3)
    # t_yh ends at macroscopic motion, far beyond the ~2 ms an elastic deflection takes to
    # cross the speed threshold
    assert min(run["t_yh_s"] for run in result["details"]["startup"]) > 0.02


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
    _check(r, r["truth"])
    for name in ("params.toml", "report.json", "sweep.csv", "friction_speed.png",
                 "breakaway.png"):
        assert (out / name).stat().st_size > 0
    params = load_params(out / "params.toml")
    assert params.ccw.f_max == pytest.approx(r["ccw"]["f_max"])
    assert params.features == FeatureFlag.fcpid()
    assert image.stat().st_size > 0


def test_run_through_counts_the_run_containing_an_index() -> None:
    flags = np.array([False, True, True, False, True, True, True, False])
    assert [_run_through(flags, k) for k in range(len(flags))] == [0, 2, 2, 0, 3, 3, 3, 0]
    assert _run_through(np.array([True, True]), 1) == 2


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


def _unidentifiable(client, options, progress=None, rig=None) -> dict:
    """What identify returns on a plant whose speed loop stick-slips through the Stribeck
    region (f_max, f_k and m_v measured, the rise never seen), without running it."""
    sweep = _sweep_points(lambda v: v > 0.007)
    report = fit_both_directions({"cw": sweep, "ccw": sweep},
                                 {d: {"f_max": 0.286, "traces": []} for d in ("cw", "ccw")},
                                 options)
    points = [{**p, "torque_std_nm": 0.0, "min_speed_rad_s": 0.0} for p in sweep]
    return {**report, "lambda_j": 0.004, "f_yh": 0.99, "sim_time_s": 1.0, "elapsed_s": 1.0,
            "_sweep": {"points": {"cw": points, "ccw": points}},
            "_breakaway_traces": {d: [RunTrace(*np.zeros((4, 10)), 0.001)]
                                  for d in ("cw", "ccw")}}


def test_cli_identify_without_omega_s_writes_the_report_and_no_params(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """The measured report and sweep are written, no params.toml or image, and the exit code
    says it failed."""
    import host.identify

    monkeypatch.setattr(host.identify, "identify", _unidentifiable)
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
    import host.identify

    monkeypatch.setattr(host.identify, "identify", _unidentifiable)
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


def test_a_relaxing_torque_has_not_settled_and_shows_its_relaxation_length() -> None:
    rng = np.random.default_rng(2)
    ticks, speed = 4000, 0.0005
    travel = np.arange(ticks) * speed * 1e-3
    noise = rng.normal(0.0, 0.5e-3, ticks)
    relaxing = 0.2 + 0.02 * np.exp(-travel / 1e-3) + noise  # L = 1 mrad: the window 1-2 mrad
    drift, tolerance, relaxation = torque_settling(relaxing[ticks // 2:], speed * 1e-3, 0.005)
    assert abs(drift) > tolerance
    assert relaxation == pytest.approx(1e-3, rel=0.2)
    flat = 0.2 + noise
    drift, tolerance, relaxation = torque_settling(flat[ticks // 2:], speed * 1e-3, 0.005)
    assert abs(drift) <= tolerance and relaxation is None
    trend = 0.2 + np.linspace(0.0, 0.01, ticks // 2)  # a trend is not noise
    drift, tolerance, _ = torque_settling(trend, speed * 1e-3, 0.005)
    assert abs(drift) > tolerance


class _MemoryRunner(_EchoRunner):
    """Every speed is met at once; the torque relaxes from the previous segment's steady
    value to this one's over RELAXATION_RAD of travel, as friction with memory does."""

    RELAXATION_RAD = 1e-3

    def run(self, segments: list) -> RunTrace:
        self.segments = segments
        speed = np.concatenate([np.full(s.duration_ticks, self.scalings.speed_from_q31(s.start))
                                for s in segments])
        steady = 0.1 + 0.05 * np.exp(-np.abs(speed) / 0.002)
        torque = np.empty_like(speed)
        value, at = 0.15, 0
        for s in segments:
            n = s.duration_ticks
            travel = np.arange(1, n + 1) * abs(speed[at]) * self.scalings.period_s
            target = steady[at]
            torque[at:at + n] = target + (value - target) * np.exp(-travel / self.RELAXATION_RAD)
            value = torque[at + n - 1]
            at += n
        torque *= np.sign(speed)
        return RunTrace(speed, speed, torque, np.zeros_like(speed), self.scalings.period_s)


def test_points_that_have_not_settled_are_run_again_longer(pid_image: ControllerImage) -> None:
    scalings = pid_image.header.scalings
    runner = _MemoryRunner(scalings)
    sweep = constant_speed_sweep(runner.run, scalings, IdentifyOptions())
    assert sweep["rerun_points"] > 0
    assert sweep["relaxation_rad"]["cw"] == pytest.approx(1e-3, rel=0.1)
    for direction in ("cw", "ccw"):
        for p in sweep["points"][direction]:
            v = p["reference_rad_s"]
            assert p["settled"], (direction, v)
            steady = 0.1 + 0.05 * math.exp(-v / 0.002)
            assert abs(p["friction_nm"]) == pytest.approx(steady, rel=0.01), (direction, v)
            if p.get("rerun"):
                assert p["duration_ticks"] > scalings.ticks(IdentifyOptions().segment_s)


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
