"""``fcpid campaign``: specs, plants, the pure cases, the streamed table, the statistics, and
the campaign as a user runs it (local workers, an existing scheduler, a kill and a rerun)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.platform.config import TABLE1, reference_platform
from host.identification.options import MOTION_THRESHOLD_RAD_S
from host.image_builder import build_controller_image
from host.params import REFERENCE_PARAMS, load_params
from protocol.image import FeatureFlag
from protocol.modes import ControlMode
from protocol.tomlschema import ConfigError
from protocol.uds import SegmentFlag, SegmentSpec
from workbench.campaigns.model import PER_PLANT, Case, ImageSpec
from workbench.campaigns.report import quantile, statistics
from workbench.campaigns.spec import load_spec, plant_platform
from workbench.campaigns.table import CaseTable
from workbench.campaigns.worker import prepare_image, run_case
from workbench.cli import EXIT_USAGE, main
from workbench.cosim_runner import CosimSequenceRunner, identify_on_cosim
from workbench.cosim_tuning import ziegler_nichols
from workbench.demo import quick_options
from workbench.study import Plan

DATA = Path(__file__).resolve().parent.parent / "data"
TINY_PLAN = {"square_periods": 3, "isolation_periods": 1}
"""Shortened experiments: a case takes a tenth of a second."""


def _spec(tmp_path: Path, **sections: dict) -> Path:
    """A spec file: the tiny campaign below, with ``sections`` replacing its tables."""
    doc = {"campaign": {"controllers": ["pid", "fcpid"], "experiments": ["square", "isolation"],
                        "seeds": 2},
           "plan": TINY_PLAN,
           "plants": {"platforms": ["reference", str(DATA / "still_platform.toml")],
                      "grid": {"friction.scale": [0.7, 1.3]}},
           **sections}
    lines = []

    def emit(prefix: str, table: dict) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        lines.append(f"[{prefix}]")
        lines.extend(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in scalars.items())
        for k, v in table.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}", v)

    for name, table in doc.items():
        emit(name, table)
    path = tmp_path / "spec.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# -- specs and plants ----------------------------------------------------------------------
def test_a_grid_expands_to_every_platform_parameter_controller_and_seed(tmp_path: Path) -> None:
    spec = load_spec(_spec(tmp_path))
    assert len(spec.plants) == 4 and len(spec.cases) == 4 * 2 * 2
    assert [(p.platform_name.endswith("still_platform.toml"), p.parameters["friction.scale"])
            for p in spec.plants] == [(False, 0.7), (False, 1.3), (True, 0.7), (True, 1.3)]
    first = spec.cases[:4]
    assert [(c.plant, c.controller, c.seed) for c in first] == [
        (0, "pid", 1), (0, "pid", 2), (0, "fcpid", 1), (0, "fcpid", 2)]
    assert spec.plants[1].config.friction.drift == pytest.approx(1.3)
    assert spec.plants[2].config.base.motion == "none"
    assert spec.header[:6] == ["case", "plant", "platform", "friction.scale", "controller",
                               "seed"]


def test_plant_parameters_scale_or_set_the_platform() -> None:
    cfg = plant_platform({"axis": {"load_inertia_kg_m2": 0.01}}, None, {
        "friction.scale_cw": 1.2, "axis.inertia_scale": 0.5, "gyro.delay_samples": 2,
        "memory.slip_distance_rad": 0.001, "presliding.stiffness_nm_per_rad": 2000.0})
    ref = reference_platform()
    assert cfg.friction.cw.f_max == pytest.approx(1.2 * TABLE1["cw"].f_max)
    assert cfg.friction.cw.m_v == pytest.approx(1.2 * TABLE1["cw"].m_v)
    assert cfg.friction.cw.omega_s == TABLE1["cw"].omega_s  # a speed, not a friction level
    assert cfg.friction.ccw == TABLE1["ccw"]
    assert cfg.axis.load_inertia_kg_m2 == pytest.approx(0.005)  # the file's value, halved
    assert cfg.axis.motor_inertia_kg_m2 == pytest.approx(0.5 * ref.axis.motor_inertia_kg_m2)
    assert cfg.gyro.delay_samples == 2
    assert (cfg.memory.slip_distance_cw_rad, cfg.memory.slip_distance_ccw_rad) == (0.001, 0.001)
    assert cfg.presliding.stiffness_nm_per_rad == 2000.0


def test_a_sample_is_drawn_from_its_seed_within_the_ranges(tmp_path: Path) -> None:
    sample = {"count": 5, "seed": 3, "friction.scale_ccw": [0.7, 1.3],
              "gyro.delay_samples": [0, 2]}
    plants = load_spec(_spec(tmp_path, plants={"sample": sample})).plants
    again = load_spec(_spec(tmp_path, plants={"sample": sample})).plants
    other = load_spec(_spec(tmp_path, plants={"sample": {**sample, "seed": 4}})).plants
    values = [p.parameters for p in plants]
    assert values == [p.parameters for p in again] != [p.parameters for p in other]
    assert all(0.7 <= v["friction.scale_ccw"] <= 1.3 for v in values)
    assert all(isinstance(v["gyro.delay_samples"], int) and 0 <= v["gyro.delay_samples"] <= 2
               for v in values)


@pytest.mark.parametrize(("change", "message"), [
    ({"campaign": {"controllers": ["pid", "lqr"]}}, "unknown 'lqr'"),
    ({"campaign": {"seeds": 0}}, "campaign.seeds"),
    ({"campaign": {"controllers": ["pid"], "colour": "red"}}, "unknown key campaign.colour"),
    ({"plants": {"grid": {"gyro.colour": [1]}}}, "unknown plant parameter 'gyro.colour'"),
    ({"plants": {"grid": {"gyro.delay_samples": [1.5]}}}, "expected an integer"),
    ({"plants": {"grid": {}, "sample": {"count": 2}}}, "a grid or a sample, not both"),
    ({"plants": {"platforms": ["missing.toml"]}}, "no such file"),
    ({"image": {"mode": "each"}}, "image.mode"),
    ({"image": {"file": "x.fcpimg", "tune": True}}, "image.file"),
    ({"plan": {"square_periods": -1}}, "plan.square_periods"),
])
def test_a_bad_spec_is_refused_naming_the_key(tmp_path: Path, change: dict,
                                              message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_spec(_spec(tmp_path, **change))


def test_the_cli_refuses_a_bad_spec_in_one_line(tmp_path: Path, capsys) -> None:
    path = _spec(tmp_path, campaign={"controllers": ["lqr"]})
    assert main(["campaign", str(path), "--out", str(tmp_path / "out")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "lqr" in err
    assert main(["campaign", str(tmp_path / "none.toml")]) == EXIT_USAGE
    assert main(["campaign", str(_spec(tmp_path)), "--workers", "0"]) == EXIT_USAGE


@pytest.mark.parametrize("content", ["", "# nothing but a comment\n",
                                     '[plants]\nplatforms = ["reference"]\n'])
def test_a_spec_without_its_campaign_table_runs_nothing(tmp_path: Path, capsys,
                                                        content: str) -> None:
    """An empty spec ran 30 cases of defaults nobody asked for."""
    path = tmp_path / "spec.toml"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(ConfigError, match=r"a spec has at least a \[campaign\] table"):
        load_spec(path)
    assert main(["campaign", str(path), "--out", str(tmp_path / "out")]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: ") and err.count("\n") == 1
    assert ("an empty spec" if "plants" not in content else "no [campaign] table") in err
    assert "docs/campaigns.md" in err and not (tmp_path / "out").exists()


# -- what runs on a worker -----------------------------------------------------------------
def test_a_case_is_a_pure_function_of_its_spec(tmp_path: Path) -> None:
    spec = load_spec(_spec(tmp_path))
    prepared = prepare_image(spec.image, spec.nominal)
    case = spec.cases[2]  # fcpid, seed 1, friction x 0.7
    run = [run_case(case, spec.plants[case.plant].config, prepared, spec.experiments,
                    spec.plan) for _ in range(2)]
    assert run[0] == run[1] and "error" not in run[0]
    assert run[0]["sim_time_s"] == pytest.approx(3 * 0.36 + 2.0 + 1.0)
    other_seed = run_case(spec.cases[3], spec.plants[0].config, prepared, spec.experiments,
                          spec.plan)
    assert other_seed["figures"] != run[0]["figures"]
    assert math.isfinite(run[0]["figures"]["isolation.isolation_db"])


def test_a_failing_case_returns_its_error() -> None:
    still = reference_platform().with_base("none")
    spec_image = ImageSpec(params_text=REFERENCE_PARAMS.read_text(encoding="utf-8"), tune=False)
    prepared = prepare_image(spec_image, still)
    result = run_case(Case(0, 0, "pid", 1), still, prepared, ("isolation",), Plan())
    assert result == {"error": "ValueError: the base did not move: the platform has no base "
                               "motion configured"}
    assert run_case(Case(0, 0, "pid", 1), still, {"error": "image: x"}, ("square",),
                    Plan()) == {"error": "image: x"}


def test_per_plant_images_are_identified_on_their_plant() -> None:
    """The realistic case: tuned, identified (fcpid identify's tests on the co-simulation)
    and built on a plant whose friction is 20 % above Table 1."""
    plant = reference_platform().with_friction(drift=1.2)
    image = ImageSpec(mode=PER_PLANT, params_text=REFERENCE_PARAMS.read_text(encoding="utf-8"),
                      identify=True, identification=quick_options().identify)
    prepared = prepare_image(image, plant)
    info = prepared["info"]
    for direction in ("cw", "ccw"):
        for key in ("f_max", "f_k", "m_v"):
            assert info["identified"][direction][key] == pytest.approx(
                info["truth"][direction][key], rel=0.05), (direction, key)
        assert info["truth"][direction]["f_k"] == pytest.approx(
            1.2 * TABLE1[direction].f_k)
    assert info["tuned"]["kp"] > 0


def test_the_cosim_runner_ends_a_stop_on_motion_segment_as_the_drive_does(pid_image) -> None:
    """The sequencer sees each tick's gyro: the ramp ends on the first tick beyond the
    motion threshold, the next segment starts on that tick, and the trace is the ticks the
    sequence ran."""
    runner = CosimSequenceRunner(pid_image, reference_platform(), seed=1)
    scalings = pid_image.header.scalings
    runner.motion_threshold_q31 = scalings.speed_to_q31(MOTION_THRESHOLD_RAD_S)
    ramp = SegmentSpec(int(ControlMode.TORQUE), 4000, 0, scalings.torque_to_q15(1.0),
                       SegmentFlag.STOP_ON_MOTION)
    rest = SegmentSpec(int(ControlMode.TORQUE), 100, 0)
    trace = runner.run([ramp, rest])
    beyond = [i for i, w in enumerate(trace.measured_rad_s) if abs(w) > MOTION_THRESHOLD_RAD_S]
    assert 500 < beyond[0] < 4000
    assert len(trace) == beyond[0] + 100 and runner.sim_ticks == len(trace)
    assert trace.command_nm[beyond[0]:].tolist() == [0.0] * 100
    assert trace.command_nm[beyond[0] - 1] == pytest.approx(beyond[0] / 4000, abs=1e-3)


@pytest.fixture(scope="module")
def factory_image():
    """The tuned PID baseline, as identification starts from."""
    params = ziegler_nichols(load_params(REFERENCE_PARAMS), reference_platform()).params
    return build_controller_image(params.with_features(FeatureFlag.pid_baseline()))


def test_identification_on_the_cosimulation_finds_table_1(factory_image) -> None:
    result = identify_on_cosim(factory_image, reference_platform(), quick_options().identify)
    assert result.error is None
    for direction in ("cw", "ccw"):
        for key in ("f_max", "f_k", "m_v"):
            assert getattr(result.friction(direction), key) == pytest.approx(
                getattr(TABLE1[direction], key), rel=0.05), (direction, key)


# -- the table and the statistics ----------------------------------------------------------
def test_the_table_keeps_whole_rows_and_the_last_of_a_case(tmp_path: Path) -> None:
    table = CaseTable(tmp_path / "cases.csv", ["case", "value", "error"])
    table.append({"case": "0", "value": "1.5", "error": ""})
    table.append({"case": "1", "value": "", "error": "ValueError: a, b"})
    table.append({"case": "0", "value": "2.5", "error": ""})
    with table.path.open("a", encoding="utf-8") as fh:
        fh.write("2,3.")  # a row cut short by a kill
    rows = table.load()
    assert rows == {0: {"case": "0", "value": "2.5", "error": ""},
                    1: {"case": "1", "value": "", "error": "ValueError: a, b"}}
    assert table.path.read_text(encoding="utf-8").endswith("\n")  # the cut row is gone
    table.rewrite(rows)
    assert table.path.read_text(encoding="utf-8").splitlines() == [
        "case,value,error", "0,2.5,", '1,,"ValueError: a, b"']
    with pytest.raises(ValueError, match="columns"):
        CaseTable(table.path, ["case", "other", "error"]).load()


def test_the_table_and_the_images_are_not_written_through_planted_links(
        tmp_path: Path) -> None:
    from workbench.campaigns.run import _save_prepared

    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    (out / "images").mkdir(parents=True)
    for planted in (out / "cases.csv.tmp", out / "images" / "shared.fcpimg.tmp"):
        planted.symlink_to(victim)  # the fixed names the writes once went through
    table = CaseTable(out / "cases.csv", ["case", "value", "error"])
    table.rewrite({0: {"case": "0", "value": "1.5", "error": ""}})
    _save_prepared(out / "images", "shared", {"image": b"\x01\x02", "info": {"source": "x"}})
    assert victim.read_text() == "precious\n"
    assert table.path.read_text(encoding="utf-8") == "case,value,error\n0,1.5,\n"
    assert (out / "images" / "shared.fcpimg").read_bytes() == b"\x01\x02"
    assert {p.name for p in out.iterdir()} == {"cases.csv", "cases.csv.tmp", "images"}


def test_quantiles_stay_never_where_they_touch_never() -> None:
    assert quantile([1.0, 2.0, 3.0, 4.0], 0.5) == 2.5
    assert quantile([1.0, 2.0, 3.0, 4.0], 0.1) == pytest.approx(1.3)
    assert quantile([1.0, math.inf, math.inf], 0.5) == math.inf
    assert quantile([1.0, 2.0, math.inf], 0.5) == 2.0


def test_statistics_and_win_rates_pair_cases_by_plant_and_seed() -> None:
    def row(plant: int, seed: int, controller: str, error: str, response: str,
            db: str) -> dict[str, str]:
        return {"plant": str(plant), "seed": str(seed), "controller": controller,
                "square.steady_state_error_deg_s": error, "square.response_time_ms": response,
                "square.overshoot_pct": "1.0", "error": "", "isolation.max_error_deg": "0.1",
                "isolation.isolation_db": db}

    rows = [row(0, 1, "pid", "0.2", "", "-50.0"), row(0, 1, "fcpid", "0.1", "12.0", "-60.0"),
            row(0, 2, "pid", "0.2", "", "-50.0"), row(0, 2, "fcpid", "0.3", "", "-40.0"),
            row(1, 1, "pid", "0.1", "20.0", "-55.0"), row(1, 1, "fcpid", "0.1", "30.0",
                                                          "-56.0"),
            {**row(1, 2, "fcpid", "9.0", "1.0", "-99.0"), "error": "ValueError: boom"}]
    stats = statistics(rows, ("pid", "fcpid"), ("square", "isolation"))
    fcpid = stats["fcpid"]
    assert fcpid["steady_state_error_deg_s"]["cases"] == 3  # the failed case is left out
    assert fcpid["steady_state_error_deg_s"]["median"] == 0.1
    assert fcpid["steady_state_error_deg_s"]["worst"] == 0.3
    # better on (0,1), worse on (0,2), equal on (1,1)
    assert (fcpid["steady_state_error_deg_s"]["win_rate"],
            fcpid["steady_state_error_deg_s"]["tie_rate"]) == (1 / 3, 1 / 3)
    # a response that never settles is worse than any that does; two nevers tie
    response = fcpid["response_time_ms"]
    assert (response["win_rate"], response["tie_rate"], response["loss_rate"]) == (
        1 / 3, 1 / 3, 1 / 3)
    assert response["unreached"] == 1 and response["worst"] == math.inf
    assert stats["pid"]["response_time_ms"]["median"] == math.inf
    assert "win_rate" not in stats["pid"]["isolation_db"]
    assert fcpid["isolation_db"]["win_rate"] == pytest.approx(2 / 3)


# -- the campaign as a user runs it --------------------------------------------------------
@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny campaign (its still platform's isolation cases fail) run with 2 workers."""
    base = tmp_path_factory.mktemp("campaign")
    spec = _spec(base)
    assert main(["campaign", str(spec), "--out", str(base / "two"), "--workers", "2",
                 "--json", str(base / "two.json")]) == 0
    return base


def test_the_campaign_streams_a_table_and_reports(campaign_dir: Path) -> None:
    out = campaign_dir / "two"
    lines = (out / "cases.csv").read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1 + 16
    doc = json.loads((campaign_dir / "two.json").read_text())
    assert doc == json.loads((out / "campaign.json").read_text())
    assert (doc["cases"], doc["failed"], doc["ran"], doc["reused"]) == (16, 8, 16, 0)
    failed = [line for line in lines[1:] if "the base did not move" in line]
    assert len(failed) == 8 and all("still_platform.toml" in f for f in failed)
    assert set(doc["statistics"]) == {"pid", "fcpid"}
    assert doc["statistics"]["fcpid"]["isolation_db"]["cases"] == 4
    markdown = (out / "report.md").read_text(encoding="utf-8")
    assert "## Robustness" in markdown and "## Failed cases (8)" in markdown
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "<title>fcpid campaign: spec</title>" in html and "data:image/png;base64" in html
    assert (out / "histograms.png").stat().st_size > 0
    assert (out / "against_friction_scale.png").stat().st_size > 0


def test_one_worker_gives_the_same_table_and_a_rerun_runs_nothing(
        campaign_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = campaign_dir / "spec.toml"
    out = campaign_dir / "one"
    assert main(["campaign", str(spec), "--out", str(out), "--workers", "1"]) == 0
    assert (out / "cases.csv").read_bytes() == (campaign_dir / "two" / "cases.csv").read_bytes()
    capsys.readouterr()
    assert main(["campaign", str(spec), "--out", str(out), "--json",
                 str(campaign_dir / "again.json")]) == 0
    summary = capsys.readouterr().out
    assert "16 cases (8 failed); this run: 0 in" in summary and "[red]" not in summary
    again = json.loads((campaign_dir / "again.json").read_text())
    assert (again["ran"], again["reused"]) == (0, 16)
    other = _spec(campaign_dir / "one", campaign={"seeds": 3})
    assert main(["campaign", str(other), "--out", str(out)]) == EXIT_USAGE  # another spec


def _dask(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "distributed.cli." + args[0], *args[1:]],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_an_existing_scheduler_on_loopback_gives_the_same_table(campaign_dir: Path) -> None:
    """A dask-scheduler and a dask-worker started here, bound to 127.0.0.1, no dashboard."""
    address_file = campaign_dir / "scheduler.json"
    scheduler = _dask("dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                      "--scheduler-file", str(address_file))
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not address_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(address_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = _dask("dask_worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                       "--nthreads", "1", "--no-dashboard")
        out = campaign_dir / "cluster"
        assert main(["campaign", str(campaign_dir / "spec.toml"), "--out", str(out),
                     "--scheduler", address]) == 0
        assert (out / "cases.csv").read_bytes() == (
            campaign_dir / "two" / "cases.csv").read_bytes()
    finally:
        for process in (worker, scheduler):
            if process is not None:
                process.terminate()
                process.wait(30)


def test_a_killed_campaign_finishes_only_the_missing_cases(campaign_dir: Path) -> None:
    """The real command in a subprocess, killed (SIGKILL) once a few cases are recorded; the
    same command then runs only the rest, and the table is a whole run's."""
    psutil = pytest.importorskip("psutil")
    out = campaign_dir / "killed"
    table = out / "cases.csv"
    spec = campaign_dir / "spec.toml"
    process = subprocess.Popen([sys.executable, "-m", "workbench.cli", "campaign", str(spec),
                                "--out", str(out), "--workers", "1"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               cwd=Path(__file__).resolve().parents[2])
    children: list = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and process.poll() is None:
            if table.exists() and table.read_text(encoding="utf-8").count("\n") >= 3:
                break
            children = psutil.Process(process.pid).children(recursive=True) or children
            time.sleep(0.02)
        os.kill(process.pid, signal.SIGKILL)
        process.wait(10)
    finally:
        if process.poll() is None:
            process.kill()
    recorded = table.read_text(encoding="utf-8").count("\n") - 1
    assert 2 <= recorded < 16, recorded
    # the workers follow their parent: none is left running
    _, alive = psutil.wait_procs(children, timeout=15)
    for child in alive:
        child.kill()
    assert not alive
    before = table.read_text(encoding="utf-8").splitlines()[1:]
    assert main(["campaign", str(spec), "--out", str(out), "--workers", "1", "--json",
                 str(campaign_dir / "resumed.json")]) == 0
    resumed = json.loads((campaign_dir / "resumed.json").read_text())
    assert (resumed["ran"], resumed["reused"]) == (16 - recorded, recorded)
    after = (out / "cases.csv").read_bytes()
    assert after == (campaign_dir / "two" / "cases.csv").read_bytes()
    assert set(before) <= set(after.decode("utf-8").splitlines())


def test_pip_install_without_dask_still_says_what_to_install(monkeypatch, tmp_path: Path,
                                                             capsys) -> None:
    import workbench.campaigns.run

    monkeypatch.setattr(workbench.campaigns.run, "dask_available", lambda: False)
    assert main(["campaign", str(_spec(tmp_path)), "--out", str(tmp_path / "o")]) == EXIT_USAGE
    assert "pip install -e '.[campaign]'" in capsys.readouterr().err


def test_the_shipped_spec_is_valid_and_has_200_cases() -> None:
    root = Path(__file__).resolve().parents[2]
    spec = load_spec(root / "docs" / "campaigns" / "friction_drift.toml")
    assert len(spec.cases) >= 200
    assert spec.controllers == ("pid", "fcpid", "fcpid-presliding", "fcpid-observer")
    assert len(spec.seeds) == 10
    scales = sorted(p.parameters["friction.scale"] for p in spec.plants)
    assert (scales[0], scales[-1]) == (0.7, 1.3)
    sample = load_spec(root / "docs" / "campaigns" / "plant_sample.toml")
    assert sample.image.mode == PER_PLANT and all(p.config for p in sample.plants)


def test_the_platform_file_specs_cover_every_platform_file_in_the_repository() -> None:
    root = Path(__file__).resolve().parents[2]
    with_base = load_spec(root / "docs" / "campaigns" / "platform_files.toml")
    still = load_spec(root / "docs" / "campaigns" / "platform_files_still.toml")
    assert (len(with_base.cases), len(still.cases)) == (250, 50)
    assert with_base.image.mode == still.image.mode == PER_PLANT
    assert "isolation" in with_base.experiments and "isolation" not in still.experiments
    files = {Path(p.platform_name).name for spec in (with_base, still) for p in spec.plants}
    shipped = {p.name for p in (root / "tests" / "data").glob("*_platform.toml")}
    assert files == {"reference"} | shipped
