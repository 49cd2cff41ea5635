"""The calibration ranking: PID figures only, bounds for speeds outside the search range."""

from __future__ import annotations

import math

import pytest

from firmware_sim.platform.config import reference_platform
from host.design import m_dyna_slope
from protocol.image import FrictionParams
from tools.calibrate import constant_speed_holds, pid_distance, sliding_stability, summary


def _result(iso_db: float, lss: float | None, square_error: float = 0.1) -> dict:
    return {"pid": {"isolation_db": iso_db, "lowest_smooth_speed_deg_s": lss,
                    "square": {"steady_state_error_deg_s": square_error}},
            "fcpid": {"isolation_db": 0.0, "lowest_smooth_speed_deg_s": None}}


def test_the_paper_figures_are_at_distance_zero_and_tolerances_are_units() -> None:
    assert pid_distance(_result(-38.1, 0.0328)) == 0.0
    assert math.isclose(pid_distance(_result(-40.1, 0.0328)), 1.0)
    assert math.isclose(pid_distance(_result(-38.1, 0.0328 * 1.25)), 1.0)


def test_out_of_range_speeds_count_as_their_bound_and_fcpid_never_counts() -> None:
    at_ceiling = pid_distance(_result(-38.1, 0.1))
    assert pid_distance(_result(-38.1, None)) == at_ceiling  # not smooth even at 0.1 °/s
    assert pid_distance(_result(-38.1, 0.001)) > at_ceiling
    changed = _result(-38.1, 0.0328)
    changed["fcpid"] = {"isolation_db": -99.0, "lowest_smooth_speed_deg_s": 1e-6}
    assert pid_distance(changed) == 0.0


def test_an_oscillating_pid_is_disqualified() -> None:
    assert pid_distance(_result(-38.1, 0.0328, square_error=1.2)) == math.inf
    assert pid_distance(_result(-38.1, 0.0328, square_error=0.6)) == 0.0  # crawl and spikes


def test_summary_prints_the_figures_beside_the_papers() -> None:
    entry = {"isolation_db": -39.77, "lowest_smooth_speed_deg_s": None,
             "square": {"steady_state_error_deg_s": 0.582, "overshoot_pct": 68.6},
             "identification_sweep": {"steady_points": 12, "of": 20,
                                      "omega_s_error_pct": {"cw": None, "ccw": 14.6}}}
    doc = {"platform": "cand.toml", "pid_distance": 5.0,
           "tuning": {"speed_ku": 5.47, "speed_tu_s": 0.0265, "kp": 1.81, "ki": 136.2,
                      "kd": 0.0159, "kpos": 30.0},
           "pid": entry, "fcpid": {**entry, "lowest_smooth_speed_deg_s": 0.001},
           "sliding_stability": sliding_stability(reference_platform(), 1.81)}
    text = summary(doc)
    assert "| isolation | -39.8 dB | -38.1 dB | -39.8 dB | -44.7 dB |" in text
    assert "| lowest smooth speed | > 0.1 °/s | 0.0328 °/s | ≤ 0.001 °/s |" in text
    assert "0.582 °/s / 69 %" in text and "12 of 20" in text and "5.0" in text
    assert "under Kp 1.81" in text and "needs Kp ≥ 76.7" in text
    assert "omega_s from the sweep not identified / +15 %" in text
    ranked = summary({"ranked": [{"overrides": {"gyro.delay_samples": 4}, "pid": entry,
                                  "pid_distance": 5.04}]})
    assert "| gyro.delay_samples 4 | -39.8 dB | > 0.1 °/s |" in ranked
    assert "| 12/20 | not identified / +15 % | 5.0 |" in ranked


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


def test_the_reference_pid_slides_steadily_at_0_3_and_oscillates_at_0_2_deg_s_ccw() -> None:
    """Exp. 1's 0.2 °/s lies in the band where Table 1's curve falls faster than Kp damps."""
    from firmware_sim.platform.config import reference_platform as ref
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params
    from host.tuning import ziegler_nichols
    from protocol.image import FeatureFlag
    from tools.cosim_runner import CosimSequenceRunner

    platform = ref()
    tuned = ziegler_nichols(load_params(REFERENCE_PARAMS), platform).params
    image = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    holds = constant_speed_holds(CosimSequenceRunner(image, platform, seed=1),
                                 image.header.scalings)
    for direction in ("cw", "ccw"):
        assert holds[direction]["0.3"]["oscillating_runs"] == 0
        assert holds[direction]["0.3"]["max_error_deg_s"] < 0.05
    assert holds["ccw"]["0.2"]["oscillating_runs"] >= 1
    assert holds["ccw"]["0.2"]["max_error_deg_s"] > 0.1
