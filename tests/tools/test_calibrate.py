"""The calibration ranking: PID figures only, bounds for speeds outside the search range."""

from __future__ import annotations

import math

from tools.calibrate import pid_distance, summary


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
             "identification_sweep": {"steady_points": 12, "of": 20}}
    doc = {"platform": "cand.toml", "pid_distance": 5.0,
           "tuning": {"speed_ku": 5.47, "speed_tu_s": 0.0265, "kp": 1.81, "ki": 136.2,
                      "kd": 0.0159, "kpos": 30.0},
           "pid": entry, "fcpid": {**entry, "lowest_smooth_speed_deg_s": 0.001}}
    text = summary(doc)
    assert "| isolation | -39.8 dB | -38.1 dB | -39.8 dB | -44.7 dB |" in text
    assert "| lowest smooth speed | > 0.1 °/s | 0.0328 °/s | ≤ 0.001 °/s |" in text
    assert "0.582 °/s / 69 %" in text and "12 of 20" in text and "5.0" in text
    ranked = summary({"ranked": [{"overrides": {"gyro.delay_samples": 4}, "pid": entry,
                                  "pid_distance": 5.04}]})
    assert "| gyro.delay_samples 4 | -39.8 dB | > 0.1 °/s |" in ranked and "12/20" in ranked
