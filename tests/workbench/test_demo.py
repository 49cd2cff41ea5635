"""``fcpid demo`` and ``fcpid experiment`` as a user runs them, and their reproducibility."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from firmware_sim.platform.config import reference_platform
from host.image_builder import build_controller_image
from host.params import REFERENCE_PARAMS, load_params
from host.report import best, comparison_header, comparison_rows, comparison_table
from host.sequence import Rig
from workbench.cli import EXIT_USAGE, main
from workbench.embedded import EmbeddedEmulator
from workbench.study import CONTROLLERS, DriveLab, Plan

RESULT_KEYS = ("pid", "fcpid", "fcpid_presliding", "fcpid_observer", "oracle")
"""The demo's controllers and the bound, by JSON key."""
CONTRACT = {
    "square": ("steady_state_error_deg_s", "response_time_ms", "overshoot_pct"),
    "ramp": ("lowest_smooth_speed_deg_s",),
    "isolation": ("max_error_deg", "isolation_db"),
}


def test_shortened_demo_end_to_end(tmp_path: Path) -> None:
    out, extra = tmp_path / "demo", tmp_path / "demo.json"
    assert main(["demo", "--quick", "--seed", "3", "--out", str(out), "--json",
                 str(extra)]) == 0
    doc = json.loads(extra.read_text())
    assert json.loads((out / "report.json").read_text()) == doc
    assert doc["seed"] == 3 and doc["elapsed_s"] > 0 and doc["sim_time_s"] > 10
    ident = doc["identification"]
    for d, truth in (("cw", 0.286), ("ccw", 0.359)):  # identified over the bus, near truth
        assert ident[d]["f_max"] == pytest.approx(truth, rel=0.05)
    for experiment, keys in CONTRACT.items():
        for controller in RESULT_KEYS:
            entry = doc[experiment][controller]
            for key in keys:
                assert key in entry
                value = entry[key]
                if value is None:  # never a made-up number: a reason beside it
                    assert any(k.endswith("_reason") for k in entry), entry
                else:
                    assert math.isfinite(value)
    assert doc["isolation"]["pid"]["base_amplitude_deg"] == pytest.approx(10.0, abs=0.01)
    assert doc["flash"]["state"] == "confirmed" and doc["flash"]["trial"] is False
    assert doc["flash"]["crc32"].startswith("0x")
    tuning = doc["tuning"]  # over the bus, as fcpid tune: the factory gains are placeholders
    assert tuning["written"] is True and tuning["trials"] > 10
    assert 2e-3 < tuning["speed_ultimate_period_s"] < 20e-3 and tuning["kp"] > 1.0
    for name in ("report.md", "report.html", "params.toml", "fcpid.fcpimg",
                 *(f"{e}_{c}.png" for e in CONTRACT for c in RESULT_KEYS)):
        assert (out / name).stat().st_size > 0, name
    md = (out / "report.md").read_text()
    assert ("| metric | PID | FCPID | FCPID + pre-sliding | FCPID + observer | oracle (bound) | "
            "paper PID | "
            "paper FCPID | best |" in md)
    assert "0.0328" in md and "-38.1" in md and "The oracle is not a controller" in md
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 16 and "<table>" in html
    assert (out / "friction_estimate_fcpid_observer.png").stat().st_size > 0


def _square_figures(seed: int) -> dict:
    platform = reference_platform()
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    with EmbeddedEmulator(platform, {1: image}) as emulator, \
            emulator.client(1) as client:
        lab = DriveLab(client, Rig(seed=seed), Plan(square_periods=2))
        figures = {c: lab.run("square", f)[0] for c, f in CONTROLLERS.items()}
        lab.close()
    return figures


def test_same_seed_same_figures_over_the_bus() -> None:
    first, again, other = _square_figures(4), _square_figures(4), _square_figures(5)
    assert json.dumps(first) == json.dumps(again)
    assert json.dumps(first) != json.dumps(other)  # the seed reaches the gyro noise


def test_experiment_cli(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    assert main(["experiment", "square", "--controller", "pid", "--out", str(out)]) == 0
    single = json.loads((out / "square.json").read_text())
    assert set(CONTRACT["square"]) <= set(single["square"])
    assert (out / "square_pid.png").stat().st_size > 0
    assert main(["experiment", "square", "--image", str(tmp_path / "none.fcpimg")]) == EXIT_USAGE


def test_experiment_cli_with_a_preset_whose_name_has_a_dash(tmp_path: Path) -> None:
    """``fcpid-presliding`` is ``fcpid_presliding`` in documents and plots (it crashed the
    plots with a KeyError, after the experiment, so no JSON was written)."""
    out = tmp_path / "exp"
    assert main(["experiment", "square", "--controller", "fcpid-presliding", "--out", str(out),
                 "--json", str(tmp_path / "sq.json")]) == 0
    document = json.loads((tmp_path / "sq.json").read_text())
    assert document["square"]["overshoot_pct"] > 0
    assert (out / "square_fcpid_presliding.png").stat().st_size > 0


def test_comparison_table_treats_missing_figures_honestly() -> None:
    doc = {
        "square": {"pid": {"steady_state_error_deg_s": 0.09, "response_time_ms": None,
                           "response_time_reason": "never settled", "overshoot_pct": 30.0},
                   "fcpid": {"steady_state_error_deg_s": 0.04, "response_time_ms": 12.0,
                             "overshoot_pct": 30.0}},
        "ramp": {"pid": {"lowest_smooth_speed_deg_s": 0.03},
                 "fcpid": {"lowest_smooth_speed_deg_s": None,
                           "lowest_smooth_speed_at_most_deg_s": 0.001}},
        "isolation": {"pid": {"max_error_deg": 0.1, "isolation_db": -40.0},
                      "fcpid": {"max_error_deg": 0.2, "isolation_db": -34.0}},
    }
    assert best(doc, "square", "steady_state_error_deg_s") == "FCPID"
    assert best(doc, "square", "response_time_ms") == "?"
    assert best(doc, "square", "overshoot_pct") == "tie"
    assert best(doc, "ramp", "lowest_smooth_speed_deg_s") == "FCPID"  # bound below 0.03
    assert best(doc, "isolation", "isolation_db") == "PID"
    assert comparison_header(doc) == ("metric", "PID", "FCPID", "paper PID", "paper FCPID",
                                      "best")
    # the oracle is shown as the bound, never ranked
    doc["isolation"]["oracle"] = {"max_error_deg": 0.01, "isolation_db": -90.0}
    assert best(doc, "isolation", "isolation_db") == "PID"
    assert comparison_header(doc)[3] == "oracle (bound)"
    assert {r[0]: r for r in comparison_rows(doc)}["Exp. 3 isolation (dB)"][3] == "-90"
    del doc["isolation"]["oracle"]
    rows = {r[0]: r for r in comparison_rows(doc)}
    assert rows["Exp. 1 response time (ms)"][1] == "n/a (never settled)"
    assert rows["Exp. 2 lowest smooth speed (°/s)"][2] == "≤ 0.001 (search floor)"
    assert comparison_table(doc, None).title == ("the controllers against the paper (emulated "
                                                 "reference platform)")
    assert "emulated docs/cand.toml" in comparison_table(doc, "docs/cand.toml").title
    table = comparison_table(doc)
    assert [c.header for c in table.columns] == list(comparison_header(doc))
    assert table.row_count == len(comparison_rows(doc))


def test_experiments_needing_the_truth_refuse_a_bus_without_the_rig() -> None:
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    with EmbeddedEmulator(reference_platform(), {1: image}) as emulator, \
            emulator.client(1) as client:
        lab = DriveLab(client, None)  # as on a real drive's bus
        for experiment in ("ramp", "isolation"):
            with pytest.raises(ValueError, match="true inertial angle"):
                lab.run(experiment, CONTROLLERS["fcpid"])
        with pytest.raises(ValueError, match="unknown experiment"):
            lab.run("sine", CONTROLLERS["fcpid"])
        with pytest.raises(ValueError, match="only the emulator knows"):
            lab.run_controller("square", "oracle")
        figures, run = lab.run("square", CONTROLLERS["pid"])  # telemetry alone suffices
        assert run.inertial_angle_rad is None and figures["steady_state_error_deg_s"] > 0
        lab.close()


def test_a_failing_demo_keeps_what_it_measured(tmp_path: Path, monkeypatch) -> None:
    import workbench.demo
    from host.client import DriveError

    def refuse(client, image_bytes):
        raise DriveError("drive 1 refused: securityAccessDenied (NRC 0x33)")

    monkeypatch.setattr(workbench.demo, "flash_image", refuse)
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 1  # the error is reported
    partial = json.loads((out / "partial.json").read_text())
    assert "securityAccessDenied" in partial["error"]
    assert partial["identification"]["cw"]["f_max"] == pytest.approx(0.286, rel=0.05)
    assert (out / "params.toml").exists() and not (out / "report.json").exists()


def test_a_demo_whose_identification_finds_no_omega_s_stops_there(tmp_path: Path,
                                                                   monkeypatch) -> None:
    """A plant whose loop stick-slips through the Stribeck region: no image is built from an
    unidentified model, the error says why, and the identification is kept."""
    import workbench.demo
    from host.identification.result import Identification

    real = workbench.demo.identify

    def without_omega_s(*args, **kwargs) -> Identification:
        report = real(*args, **kwargs).report
        report["ccw"]["omega_s"] = None
        report["error"] = "omega_s not identified (ccw): ccw: not identified: 0 steady ..."
        return Identification.from_report(report)

    monkeypatch.setattr(workbench.demo, "identify", without_omega_s)
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 1
    partial = json.loads((out / "partial.json").read_text())
    assert "identification: omega_s not identified (ccw)" in partial["error"]
    assert partial["identification"]["ccw"]["omega_s"] is None
    assert partial["identification"]["cw"]["f_k"] == pytest.approx(0.107, rel=0.05)
    assert not (out / "params.toml").exists() and not (out / "fcpid.fcpimg").exists()


def test_a_slow_host_rearms_later_and_gets_the_same_run() -> None:
    """Arming for a SYNC the host cannot make in time is refused (NRC 0x31); the runner arms
    further ahead, and the result does not depend on where it started."""
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    results = []
    for margin in (1, 400):
        with EmbeddedEmulator(reference_platform(), {1: image}) as emulator, \
                emulator.client(1) as client:
            lab = DriveLab(client, Rig(seed=11), Plan(square_periods=2))
            lab.runner.margin = margin
            results.append(lab.run("square", CONTROLLERS["pid"])[0])
            if margin == 1:
                assert lab.runner.margin > 1  # it had to re-arm
            lab.close()
    assert results[0] == results[1]


def test_the_oracle_runs_through_the_rig_and_bounds_the_pid() -> None:
    """The oracle is the PID baseline plus the plant's own friction (the rig adds it): on the
    same image and seed it crawls far less than the PID alone."""
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    with EmbeddedEmulator(reference_platform(), {1: image}) as emulator, \
            emulator.client(1) as client:
        lab = DriveLab(client, Rig(seed=2), Plan(square_periods=2))
        pid, _ = lab.run_controller("square", "pid")
        oracle, _ = lab.run_controller("square", "oracle")
        assert lab.rig.oracle is False  # the rig is left as it was
        lab.close()
    assert oracle["steady_state_error_deg_s"] < 0.5 * pid["steady_state_error_deg_s"]
