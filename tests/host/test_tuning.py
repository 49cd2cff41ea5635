"""Critical-proportioning tuning on the emulated platform."""

from __future__ import annotations

import math

import pytest

from firmware_sim.platform.config import platform_from_mapping, reference_platform
from host.params import ControllerParams
from host.tuning import CASCADE_RATIO, RULES, _growth
from workbench.cosim_tuning import _speed_loop_response, ziegler_nichols


def test_ultimate_gain_separates_decay_from_growth(reference_params: ControllerParams) -> None:
    result = ziegler_nichols(reference_params, reference_platform())
    k_u = result.speed.gain
    still = reference_platform().with_base("none")
    assert _growth(_speed_loop_response(reference_params, still, 0.7 * k_u)) < 0.5  # decays
    # above K_u the oscillation is sustained (torque saturation caps it at a limit cycle)
    assert _growth(_speed_loop_response(reference_params, still, 1.4 * k_u)) > 0.95
    assert 2e-3 < result.speed.period_s < 20e-3


def test_zn_rules_and_gq_are_applied(reference_params: ControllerParams) -> None:
    result = ziegler_nichols(reference_params, reference_platform(), rule="classic")
    p, k_u, t_u = result.params, result.speed.gain, result.speed.period_s
    kp_ratio, ti_ratio, td_ratio = RULES["classic"]
    assert p.kp == pytest.approx(kp_ratio * k_u)
    assert p.ki == pytest.approx(p.kp / (ti_ratio * t_u))
    assert p.kd == pytest.approx(p.kp * td_ratio * t_u)
    assert p.kpos == pytest.approx(2 * math.pi * result.loop_bandwidth_hz / CASCADE_RATIO)
    assert 5.0 < result.loop_bandwidth_hz < 500.0 and math.isfinite(p.loop_bandwidth_hz)
    zn_outer = ziegler_nichols(reference_params, reference_platform(), position_rule="zn")
    assert zn_outer.params.kpos == pytest.approx(0.5 * zn_outer.position.gain)
    # friction and the FCPID additions are untouched
    assert p.cw == reference_params.cw and p.lambda_j == reference_params.lambda_j


def test_ultimate_gain_is_the_onset_not_the_saturated_plateau(
        reference_params: ControllerParams) -> None:
    """Above K_u the P loop settles in a torque-saturated limit cycle whose growth ratio
    scatters around 1; K_u is where that starts, so the gain just below it decays clearly
    and the tuned loop is the same on repeated runs (no plateau wandering)."""
    slow = platform_from_mapping({"gyro": {"bandwidth_hz": 40.0}}).with_base("none")
    k_u = ziegler_nichols(reference_params, slow).speed.gain
    assert _growth(_speed_loop_response(reference_params, slow, 0.9 * k_u)) < 0.5
    assert _growth(_speed_loop_response(reference_params, slow, 1.1 * k_u)) > 0.9
    # a 40 Hz gyro lags more than the 100 Hz reference: a lower ultimate gain
    assert k_u < ziegler_nichols(reference_params, reference_platform()).speed.gain
