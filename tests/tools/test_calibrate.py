"""The calibration ranking: the owner's targets in their order, FCPID never counts."""

from __future__ import annotations

import math

import pytest

from firmware_sim.platform.config import reference_platform
from host.design import m_dyna_slope
from protocol.image import FrictionParams
from tools.calibrate import (
    constant_speed_holds,
    grid_platform,
    rank_key,
    sliding_stability,
    summary,
    targets,
)


def _square(error: float, response: float | None, overshoot: float) -> dict:
    return {"square": {"steady_state_error_deg_s": error, "response_time_ms": response,
                       "overshoot_pct": overshoot}}


def _result(iso_db: float = -62.0, omega_s_pct: float | None = 10.0,
            oracle: tuple = (0.03, 15.0, 20.0), pid: tuple = (0.15, None, 35.0),
            ramps: float = 2.0) -> dict:
    errors = {"f_k": 0.1, "m_v": -0.2, "omega_s": omega_s_pct}
    result = {"pid": {**_square(*pid), "isolation_db": iso_db,
                      "identification_sweep": {"errors_pct": {"cw": errors, "ccw": errors}},
                      "ramp_max_error_arcsec": {"0.0328": ramps, "0.05": ramps, "0.1": ramps}},
              "oracle": _square(*oracle)}
    result["targets"] = targets(result)
    return result


def test_each_target_is_judged_against_its_limit() -> None:
    t = _result()["targets"]
    assert all(t[k]["met"] for k in ("identification", "oracle", "pid_crawl", "pid_ramps"))
    assert not t["pid_isolation"]["met"]
    assert t["pid_isolation"]["beyond_band_db"] == pytest.approx(-38.1 - 2.0 + 62.0)
    assert targets(_result(iso_db=-39.9))["pid_isolation"]["met"]
    assert not targets(_result(omega_s_pct=26.0))["identification"]["met"]
    assert not targets(_result(omega_s_pct=None))["identification"]["met"]  # not identified
    assert not targets(_result(oracle=(0.03, None, 20.0)))["oracle"]["met"]  # never settles
    assert not targets(_result(oracle=(0.03, 21.0, 20.0)))["oracle"]["met"]
    assert not targets(_result(oracle=(0.03, 15.0, 31.0)))["oracle"]["met"]
    assert not targets(_result(pid=(0.09, None, 35.0)))["pid_crawl"]["met"]
    assert not targets(_result(pid=(0.15, None, 19.0)))["pid_crawl"]["met"]
    assert not targets(_result(ramps=10.5))["pid_ramps"]["met"]


def test_the_ranking_follows_the_owners_priorities() -> None:
    """Identification outranks the oracle, the oracle the PID crawl, the crawl the isolation;
    the isolation counts by its distance beyond the ±2 dB band, the ramps only after it."""
    best = _result(iso_db=-50.0)
    ranked = sorted([_result(iso_db=-38.1, omega_s_pct=30.0),  # isolation exact, 1 missed
                     _result(iso_db=-38.1, oracle=(0.2, None, 200.0)),  # 2 missed
                     _result(iso_db=-38.1, pid=(0.05, 30.0, 5.0)),  # 3 missed
                     _result(iso_db=-62.0), best,
                     _result(iso_db=-50.0, ramps=30.0)], key=rank_key)
    assert ranked[0] is best
    assert ranked[1]["pid"]["ramp_max_error_arcsec"]["0.1"] == 30.0  # same distance, rough
    assert ranked[2]["pid"]["isolation_db"] == -62.0
    assert [r["targets"]["pid_crawl"]["met"] for r in ranked[3:]] == [False, True, True]
    assert not ranked[4]["targets"]["oracle"]["met"]
    assert not ranked[5]["targets"]["identification"]["met"]


def test_fcpid_figures_never_enter_the_ranking() -> None:
    plain = _result()
    with_fcpid = _result()
    with_fcpid["fcpid"] = _square(0.0, 1.0, 0.0) | {"isolation_db": -99.0}
    assert rank_key(plain) == rank_key(with_fcpid)


def test_grid_points_get_the_sub_steps_their_dynamics_need() -> None:
    light = grid_platform({"axis.inertia_scale": 0.25, "presliding.damping_nms_per_rad": 18.0,
                           "memory.slip_distance_rad": 1e-3})
    assert light.axis.sub_steps > 8 and light.axis.motor_inertia_kg_m2 == pytest.approx(0.001)
    assert light.memory.slip_distance_cw_rad == light.memory.slip_distance_ccw_rad == 1e-3


def test_summary_prints_the_targets_and_the_figures_beside_the_papers() -> None:
    result = _result(iso_db=-61.96)
    doc = {"platform": "reference", **result,
           "tuning": {"speed_ku": 22.8, "speed_tu_s": 0.00916, "kp": 7.54, "ki": 1645.0,
                      "kd": 0.023, "kpos": 111.0},
           "fcpid": {**_square(0.4, None, 300.0), "isolation_db": -70.0,
                     "lowest_smooth_speed_deg_s": 0.001},
           "sliding_stability": sliding_stability(reference_platform(), 7.54)}
    doc["pid"]["identification_sweep"].update(steady_points=20, of=20, reruns=4)
    doc["pid"]["lowest_smooth_speed_deg_s"] = 0.001
    doc["oracle"]["lowest_smooth_speed_deg_s"] = None
    text = summary(doc)
    assert "| 4 PID isolation (−38.1 ± 2 dB) | -62.0 dB | False |" in text
    assert "| 2 oracle Exp. 1 (≤ 0.05 °/s, ≤ 20 ms, ≤ 30 %) | 0.03 °/s, 15 ms, 20 % | True |" \
        in text
    assert "0.15 °/s, never, 35 %" in text and "20 of 20" in text and "(4 re-run)" in text
    assert "| Exp. 2 lowest smooth speed | ≤ 0.001 °/s | > 0.1 °/s | ≤ 0.001 °/s |" in text
    assert "needs Kp ≥ 76.7" in text
    ranked = summary({"ranked": [{**_result(), "overrides": {"gyro.delay_samples": 4}}]})
    assert "| 1 | gyro.delay_samples 4 | +10 % / +10 % | 0.03 °/s, 15 ms, 20 % |" in ranked


def test_sliding_is_unstable_exactly_where_table1_falls_faster_than_the_damping() -> None:
    kp = 7.54
    stability = sliding_stability(reference_platform(), kp)
    cw = stability["cw"]
    lo, hi = cw["unstable_deg_s"]
    table1_cw = FrictionParams(f_max=0.286, f_k=0.107, omega_s=0.002, m_v=0.025)
    for edge in (lo, hi):  # the damping just balances the curve's fall at both edges
        assert kp + m_dyna_slope(table1_cw, math.radians(edge)) == pytest.approx(0.0, abs=1e-6)
    assert 0.004 < lo < 0.006 and 0.2 < hi < 0.25  # 0.0048-0.22 °/s
    assert cw["square_level_unstable"]  # Exp. 1's 0.2 °/s is inside
    # The steepest fall, at omega_s/sqrt(2) (0.081 °/s, above the paper's 0.0328 °/s):
    # 2·(f_max - f_k)·e^(-1/2)/(sqrt(2)·omega_s) - m_v.
    steepest = 2 * 0.179 * math.exp(-0.5) / (math.sqrt(2) * 0.002) - 0.025
    assert cw["kp_needed_above_paper_lss"] == pytest.approx(steepest, rel=1e-4)


def test_a_loop_damping_the_whole_curve_has_no_unstable_band() -> None:
    stability = sliding_stability(reference_platform(), 100.0)
    assert stability["cw"]["unstable_deg_s"] is None
    assert stability["ccw"]["unstable_deg_s"] is None
    assert not stability["ccw"]["square_level_unstable"]


def test_frictional_memory_keeps_the_reference_pid_sliding_where_the_curve_falls() -> None:
    """Exp. 1's 0.2 °/s lies in the band where Table 1's curve falls faster than Kp damps: the
    reference's PID, without its frictional memory, ends in a limit cycle there (ccw); with
    the memory it slides steadily at 0.1, 0.2 and 0.3 °/s both ways."""
    from dataclasses import replace

    from firmware_sim.platform.config import MemoryConfig
    from firmware_sim.platform.config import reference_platform as ref
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params
    from protocol.image import FeatureFlag
    from workbench.cosim_runner import CosimSequenceRunner
    from workbench.cosim_tuning import ziegler_nichols

    platform = ref()
    tuned = ziegler_nichols(load_params(REFERENCE_PARAMS), platform).params
    image = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    memoryless = replace(platform, memory=MemoryConfig(0.0, 0.0))
    holds = {name: constant_speed_holds(CosimSequenceRunner(image, p, seed=1),
                                        image.header.scalings)
             for name, p in (("reference", platform), ("memoryless", memoryless))}
    for direction in ("cw", "ccw"):
        for speed, entry in holds["reference"][direction].items():
            assert entry["oscillating_runs"] == 0, (direction, speed)
            assert entry["max_error_deg_s"] < 0.05
    assert holds["memoryless"]["ccw"]["0.2"]["oscillating_runs"] >= 1
    assert holds["memoryless"]["ccw"]["0.2"]["max_error_deg_s"] > 0.1
