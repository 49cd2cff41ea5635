"""The platform emulator: config handling, physics truth, passivity, determinism."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.cosim import CoSimulation
from firmware_sim.platform.config import (
    REFERENCE_PLATFORM_TOML,
    load_platform,
    platform_from_mapping,
    reference_platform,
)
from firmware_sim.platform.plant import AxisPlant
from protocol.image import ControllerImage
from protocol.modes import ControlMode
from protocol.tomlschema import ConfigError
from tools.platform_doc import reference_toml
from workbench.platform_check import breakaway, steady_state

ROOT = Path(__file__).resolve().parents[2]

OTHER_PLATFORMS = {
    "asymmetric": {"friction": {"cw": {"f_max": 0.15, "f_k": 0.05, "omega_s": 0.004, "m_v": 0.01},
                                "ccw": {"f_max": 0.5, "f_k": 0.3, "omega_s": 0.001,
                                        "m_v": 0.05}}},
    "low_stribeck": {"friction": {"cw": {"omega_s": 0.0005}, "ccw": {"omega_s": 0.0008}}},
    "high_stribeck": {"friction": {"cw": {"omega_s": 0.02}, "ccw": {"omega_s": 0.03}}},
    "rigid": {"axis": {"resonance_hz": 0.0}},
}


def test_reference_toml_is_generated_from_the_schema() -> None:
    assert REFERENCE_PLATFORM_TOML.read_text() == reference_toml(), \
        "run python tools/platform_doc.py"
    assert load_platform(REFERENCE_PLATFORM_TOML) == reference_platform()


def test_partial_file_takes_reference_defaults(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text("[friction.cw]\nf_max = 0.3\n[gyro]\nnoise_rms_rad_s = 0.0\n")
    cfg = load_platform(path)
    ref = reference_platform()
    assert cfg.friction.cw.f_max == 0.3 and cfg.friction.cw.f_k == ref.friction.cw.f_k
    assert cfg.gyro.noise_rms_rad_s == 0.0 and cfg.axis == ref.axis


@pytest.mark.parametrize("doc,match", [
    ({"axis": {"inertia": 1.0}}, "unknown key axis.inertia"),
    ({"axle": {}}, r"unknown section \[axle\]"),
    ({"gyro": {"bandwidth_hz": -5.0}}, "gyro.bandwidth_hz"),
    ({"friction": {"ccw": {"f_k": 0.5}}}, "friction.ccw.f_k"),
    ({"friction": {"ripple_fraction": 0.7}}, "friction.ripple_fraction"),
    ({"base": {"motion": "spin"}}, "base.motion"),
    ({"base": {"motion": "file"}}, "base.file"),
    ({"axis": {"sub_steps": 1}}, "presliding.stiffness_nm_per_rad.*axis.sub_steps >= "),
    ({"seed": {"value": 1.5}}, "seed.value"),
])
def test_invalid_platform_names_the_key(doc: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        platform_from_mapping(doc)


def test_base_motion_from_file(tmp_path: Path) -> None:
    (tmp_path / "base.csv").write_text("time_s,angle_rad\n0,0\n1,0.1\n2,0.1\n")
    (tmp_path / "p.toml").write_text('[base]\nmotion = "file"\nfile = "base.csv"\n')
    plant = AxisPlant(load_platform(tmp_path / "p.toml"), 1e-3)
    assert plant.base.angle(0.5) == pytest.approx(0.05)
    assert plant.base.rate(0.5) == pytest.approx(0.1)
    assert plant.base.rate(1.5) == 0.0 and plant.base.angle(5.0) == pytest.approx(0.1)
    (tmp_path / "bad.toml").write_text('[base]\nmotion = "file"\nfile = "none.csv"\n')
    with pytest.raises(ConfigError, match="cannot read"):
        load_platform(tmp_path / "bad.toml")


@pytest.mark.parametrize("name", ["reference", *OTHER_PLATFORMS])
def test_steady_state_friction_is_the_configured_stribeck_curve(name: str) -> None:
    cfg = reference_platform() if name == "reference" else platform_from_mapping(
        OTHER_PLATFORMS[name])
    result = steady_state(cfg)
    for direction in ("cw", "ccw"):
        assert result[direction]["speed_rad_s"][0] == pytest.approx(1e-4)
        assert result[direction]["speed_rad_s"][-1] == pytest.approx(
            math.radians(10) * 2 * math.pi, rel=1e-6)
        assert result[direction]["max_relative_error"] < 0.005


@pytest.mark.parametrize("name", ["reference", *OTHER_PLATFORMS])
def test_breakaway_under_slow_ramp_is_f_max(name: str) -> None:
    cfg = reference_platform() if name == "reference" else platform_from_mapping(
        OTHER_PLATFORMS[name])
    for sign, f in ((1.0, cfg.friction.cw), (-1.0, cfg.friction.ccw)):
        assert breakaway(cfg, sign) == pytest.approx(f.f_max, rel=0.03)


@pytest.mark.parametrize("speed", [1e-4, 1e-3, 0.01, 0.1, 1.1])
@pytest.mark.parametrize("rigid", [True, False])
def test_free_axis_never_gains_energy(speed: float, rigid: bool) -> None:
    doc = {"axis": {"resonance_hz": 0.0}} if rigid else {}
    cfg = platform_from_mapping(doc).with_base("none")
    plant = AxisPlant(cfg, 1e-3)
    plant.w_m = plant.w_l = speed
    initial = plant.energy_j()
    for _ in range(3000):
        plant.advance(1e-3)
        now = plant.energy_j()
        # symplectic Euler keeps a modified energy: the true one may wiggle by O(w·h) per
        # step, but it never rises above where it started
        assert math.isfinite(now) and now <= initial * (1 + 1e-6)
    assert plant.energy_j() < 1e-3 * initial  # friction brought it (nearly) to rest


def test_stable_under_base_motion_at_full_rate() -> None:
    """Uncontrolled, the payload is dragged by the base through friction (10° at 1 Hz)."""
    plant = AxisPlant(reference_platform(), 1e-3)
    peak = math.radians(10) * 2 * math.pi
    for _ in range(3000):
        plant.advance(1e-3)
        assert math.isfinite(plant.w_m) and abs(plant.w_l) < 1.2 * peak
        assert abs(plant.friction_nm) < 1.0


def _trace_digest(image: ControllerImage) -> str:
    s = image.header.scalings
    amp = s.speed_to_q31(math.radians(0.2))
    mode = int(ControlMode.SPEED)
    trace = CoSimulation(image, reference_platform()).run(
        500, lambda n: (mode, amp if (n // 180) % 2 == 0 else -amp, 0))
    data = np.column_stack([trace[c] for c in trace.columns])
    return hashlib.sha256(data.tobytes()).hexdigest()


def test_same_toml_and_seed_give_identical_traces(fcpid_image: ControllerImage) -> None:
    assert _trace_digest(fcpid_image) == _trace_digest(fcpid_image)


def test_identical_across_processes(fcpid_image: ControllerImage) -> None:
    code = (
        "import sys; sys.path.insert(0, '.');"
        "from tests.firmware_sim.test_platform import _trace_digest;"
        "from host.image_builder import build_controller_image;"
        "from host.params import load_params, REFERENCE_PARAMS;"
        "from protocol.image import FeatureFlag;"
        "p = load_params(REFERENCE_PARAMS).with_features(FeatureFlag.fcpid());"
        "print(_trace_digest(build_controller_image(p)))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == _trace_digest(fcpid_image)


def test_seed_changes_the_noise_only() -> None:
    a = AxisPlant(reference_platform(), 1e-3)
    b = AxisPlant(reference_platform().with_seed(2), 1e-3)
    sa = [a.sample_gyro() for _ in range(100)]
    sb = [b.sample_gyro() for _ in range(100)]
    assert sa != sb
    assert np.std(sa) == pytest.approx(reference_platform().gyro.noise_rms_rad_s, rel=0.3)


MEMORY = {"memory": {"slip_distance_cw_rad": 1e-3, "slip_distance_ccw_rad": 5e-4}}


def test_frictional_memory_keeps_eq7_as_its_steady_state_and_f_max_as_breakaway() -> None:
    cfg = platform_from_mapping(MEMORY)
    for direction in ("cw", "ccw"):
        assert steady_state(cfg)[direction]["max_relative_error"] < 0.005
    for sign, f in ((1.0, cfg.friction.cw), (-1.0, cfg.friction.ccw)):
        assert breakaway(cfg, sign) == pytest.approx(f.f_max, rel=0.03)


@pytest.mark.parametrize("slips", [(0.0, 2e-3), (2e-3, 0.0), (5e-4, 4e-3), (4e-3, 5e-4)])
def test_a_rested_contact_breaks_away_at_f_max_whichever_way_has_the_memory(
        slips: tuple[float, float]) -> None:
    """A shaft at rest has no direction: its contact ages the same whichever way the
    structural mode's ringing last moved it, so a direction with memory breaks away at f_max
    (within 1 %; before, 0.208 N·m of 0.359 where the other way had none, and 1.7 % low where
    its saturation was the other way's) also where the other direction has no memory or a far
    shorter one. Without memory a direction keeps the 3 % of the memory-less model."""
    cfg = platform_from_mapping({"memory": {"slip_distance_cw_rad": slips[0],
                                            "slip_distance_ccw_rad": slips[1]}})
    for sign, f, slip in ((1.0, cfg.friction.cw, slips[0]), (-1.0, cfg.friction.ccw, slips[1])):
        assert breakaway(cfg, sign) == pytest.approx(f.f_max, rel=0.01 if slip else 0.03)


def test_no_coulomb_friction_leaves_only_the_viscous_part() -> None:
    """f_k = 0: beyond the Stribeck region nothing is left for the bristle to carry (and
    nothing to divide by)."""
    cfg = platform_from_mapping({"friction": {"cw": {"f_k": 0.0}}})
    plant = AxisPlant(cfg, 1e-3)
    assert plant.steady_friction_at(0.06, 1.0) == pytest.approx(cfg.friction.cw.m_v * 0.06)


@pytest.mark.parametrize("direction,slip", [("cw", 1e-3), ("ccw", 5e-4)])
def test_after_a_speed_step_the_friction_relaxes_over_the_slip_distance(direction: str,
                                                                         slip: float) -> None:
    """Stepping from omega_s to 2 omega_s, the friction starts near its old value (the memory
    still holds the slower speed's excess), not the new one, and has covered 1 - 1/e of the
    way after about L of travel: far slower than the bristle's own g/sigma_0."""
    cfg = platform_from_mapping(MEMORY).with_base("none")
    plant = AxisPlant(cfg, 1e-3)
    f = getattr(cfg.friction, direction)
    sign = 1.0 if direction == "cw" else -1.0
    v1, v2 = sign * f.omega_s, 2 * sign * f.omega_s
    h = plant.h_max
    z, age, x = 0.0, math.inf, 0.0
    for _ in range(math.ceil(40 * slip / f.omega_s / h)):
        z, age, old = plant.friction_step(v1, z, age, h, 0.0, 0.0)
    new = abs(plant.steady_friction_at(v2, 60 * slip / f.omega_s))
    at_l = None
    while x < 5 * slip:
        z, age, now = plant.friction_step(v2, z, age, h, 0.0, 0.0)
        x += abs(v2) * h
        if at_l is None and x >= slip:
            at_l = abs(now)
    covered = (abs(old) - at_l) / (abs(old) - new)
    assert 0.5 < covered < 0.75  # 1 - 1/e = 0.63 for a small step; this one is not small
    assert abs(now) == pytest.approx(new, rel=0.01)


def test_a_resting_contact_ages_back_to_breakaway() -> None:
    """Slide, stop, and the Stribeck excess comes back with dwell time: a short stop keeps
    the shaft near kinetic friction, a long one restores f_max."""
    cfg = platform_from_mapping(MEMORY).with_base("none")
    plant = AxisPlant(cfg, 1e-3)
    f = cfg.friction.cw
    h = plant.h_max
    z, age = 0.0, math.inf
    for _ in range(20_000):
        z, age, _ = plant.friction_step(0.05, z, age, h, 0.0, 0.0)  # 25 omega_s: no excess
    def excess_after(rest_s: float) -> float:
        a = age + rest_s
        m = cfg.memory.slip_distance_cw_rad / (a * f.omega_s)
        return math.exp(-m * m)
    assert excess_after(0.01) < 0.01 and excess_after(10.0) > 0.99
    # through the plant: at rest the age grows by the rest time, up to its saturation
    _, aged, _ = plant.friction_step(0.0, z, age, 0.01, 0.0, 0.0)
    assert aged == pytest.approx(age + 0.01)


def test_the_platform_check_passes_with_memory_and_names_each_check() -> None:
    from workbench.platform_check import memory_relaxation

    relaxation = memory_relaxation(platform_from_mapping(MEMORY))
    for direction, slip in (("cw", 1e-3), ("ccw", 5e-4)):
        entry = relaxation[direction]
        assert entry["slip_distance_rad"] == slip
        assert entry["relaxation_rad"] == pytest.approx(slip, rel=0.25)
    assert memory_relaxation(platform_from_mapping({"memory": {
        "slip_distance_cw_rad": 0.0, "slip_distance_ccw_rad": 0.0}}))["cw"][
        "relaxation_rad"] is None


def test_platform_check_cli_passes_and_fails_by_its_limits(tmp_path: Path, capsys) -> None:
    from workbench import platform_check
    from workbench.cli import main

    path = tmp_path / "memory.toml"
    path.write_text("[memory]\nslip_distance_cw_rad = 0.001\nslip_distance_ccw_rad = 0.0005\n")
    report_path = tmp_path / "check.json"
    assert main(["platform", "check", "--platform", str(path), "--json",
                 str(report_path)]) == 0
    import json
    checks = json.loads(report_path.read_text())["checks"]
    assert checks["passed"] and checks["memory"]["configured"]
    assert checks["steady_state"]["worst_relative_error"] < 0.005
    assert checks["breakaway"]["worst_relative_error"] < 0.03
    assert "memory: passed" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    report["memory"]["cw"]["relaxation_rad"] = 2e-3  # twice the slip distance
    assert not platform_check.checks(report)["passed"]


def test_the_oracle_adds_the_previous_periods_friction() -> None:
    plant = AxisPlant(reference_platform().with_base("none"), 1e-3)
    plant.oracle = True
    plant.set_torque_command(0.5)
    plant.end_period()
    plant.advance(1e-3)
    plant.end_period()
    friction = plant.period_friction_nm  # the bristle's mean resistance over the period
    impulse = plant.friction_impulse_nms
    assert friction == pytest.approx(impulse / 1e-3) and friction > 0.01
    plant.set_torque_command(0.5)
    assert plant.torque_cmd_nm == pytest.approx(0.5 + friction, abs=plant.torque_lsb)
    plant.oracle = False
    plant.set_torque_command(0.5)
    assert plant.torque_cmd_nm == pytest.approx(0.5, abs=plant.torque_lsb)
