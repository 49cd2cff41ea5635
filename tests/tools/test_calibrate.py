"""The calibration ranking: PID figures only, bounds for speeds outside the search range."""

from __future__ import annotations

import math

from tools.calibrate import pid_distance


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
