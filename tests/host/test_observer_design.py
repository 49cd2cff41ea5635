"""The observer's float design: the discrete models, the Kalman gain and the quantised
section (host/observer_model.py), the loop margins (host/observer_loop.py) and the rule for
the process noise and the derivative (host/observer_design.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from host.image_builder import build_controller_image, quantized_header
from host.observer_design import DERIVATIVE_SCALES, PROCESS_NOISE_GRID, choose_observer_tuning
from host.observer_loop import loop_margins, spectral_radius, step_overshoot
from host.observer_model import (
    estimate_bound_nm,
    kalman_gain,
    observer_coefficients,
    observer_model,
)
from host.params import ControllerParams, ParamsError, params_from_mapping, params_to_toml
from protocol.image import OBSERVER_MAX_STATES, FeatureFlag, parse_image
from protocol.tomlschema import parse_toml_text


def scalings(params: ControllerParams):
    return quantized_header(params).scalings


def test_the_forward_model_is_the_rigid_axis_and_the_gyro_lag(reference_params) -> None:
    o = reference_params.observer
    s = scalings(reference_params)
    m = observer_model(o, s)
    assert m.names == ("w", "g", "f", "r")
    k = s.torque_fs_nm / (o.inertia_kg_m2 * s.speed_fs_rad_s) * s.period_s
    lag = math.exp(-2 * math.pi * o.gyro_bandwidth_hz * s.period_s)
    assert m.phi[0, 2] == pytest.approx(-k) and m.gamma_new[0] == pytest.approx(k)
    assert m.phi[1, 1] == pytest.approx(lag) and m.phi[1, 0] == pytest.approx(1 - lag)
    assert m.phi[2, 3] == 1.0 and m.measured == 1 and m.disturbance == 2
    assert m.start_mask == 0b0011


def test_the_zoh_model_holds_the_old_command_for_the_actuation_delay(reference_params
                                                                     ) -> None:
    """A unit command held for a period moves the speed as k·(T − delay) at once and k·delay
    one period later (the motor's lag shifts it a little later still), k·T in all."""
    o = replace(reference_params.observer, model="zoh", motor_bandwidth_hz=0.0)
    s = scalings(reference_params)
    m = observer_model(o, s)
    k = s.torque_fs_nm / (o.inertia_kg_m2 * s.speed_fs_rad_s)
    assert m.gamma_new[0] == pytest.approx(k * (s.period_s - o.actuation_delay_s))
    assert m.gamma_prev[0] == pytest.approx(k * o.actuation_delay_s)
    with_motor = observer_model(replace(o, motor_bandwidth_hz=800.0), s)
    assert with_motor.names == ("w", "g", "m", "f", "r")
    assert with_motor.gamma_new[0] < m.gamma_new[0]


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_a_gyro_delay_is_a_delay_line_the_gyro_reads_the_end_of(reference_params,
                                                                 delay: int) -> None:
    o = replace(reference_params.observer, gyro_delay_samples=delay)
    m = observer_model(o, scalings(reference_params))
    assert len(m.names) == 4 + delay
    assert m.measured == (1 if delay == 0 else len(m.names) - 1)
    assert bin(m.start_mask).count("1") == 2 + delay


def test_too_many_states_are_refused_by_name(reference_params) -> None:
    o = replace(reference_params.observer, model="zoh", gyro_delay_samples=2)
    with pytest.raises(ParamsError, match="gyro_delay_samples"):
        observer_model(o, scalings(reference_params))


@settings(max_examples=30, deadline=None)
@given(inertia=st.floats(0.003, 0.05), gyro_hz=st.floats(30.0, 200.0),
       q=st.sampled_from(PROCESS_NOISE_GRID), delay=st.integers(0, 2))
def test_the_kalman_gain_makes_the_estimation_error_decay(reference_params, inertia: float,
                                                          gyro_hz: float, q: float,
                                                          delay: int) -> None:
    o = replace(reference_params.observer, inertia_kg_m2=inertia, gyro_bandwidth_hz=gyro_hz,
                process_noise=q, gyro_delay_samples=delay)
    s = scalings(reference_params)
    m = observer_model(o, s)
    gain = kalman_gain(m, o, s)
    error_dynamics = m.phi @ (np.eye(len(gain)) - np.outer(gain, m.c))
    assert max(abs(np.linalg.eigvals(error_dynamics))) < 1.0


def test_the_section_is_the_quantised_design(reference_params) -> None:
    s = scalings(reference_params)
    coefficients, design = observer_coefficients(reference_params, s)
    m = observer_model(reference_params.observer, s)
    gain = kalman_gain(m, reference_params.observer, s)
    n = len(m.names)
    assert coefficients.states == n
    for i in range(n):
        assert coefficients.gain_q23[i] == round(gain[i] * 2 ** 23)
        for j in range(n):
            assert coefficients.phi_q23[i * OBSERVER_MAX_STATES + j] == \
                round(m.phi[i, j] * 2 ** 23)
    assert design.inertia_kg_m2 == reference_params.observer.inertia_kg_m2
    bound = estimate_bound_nm(reference_params)
    assert bound == pytest.approx(1.25 * 0.359)  # ccw f_max above f_k + m_v at the limit
    assert abs(coefficients.bound_q31 / 2 ** 31 * s.torque_fs_nm - bound) < 1e-9
    image = build_controller_image(reference_params)
    assert parse_image(image.to_bytes()).observer == coefficients


def test_a_coefficient_beyond_q8_23_is_refused_by_name(reference_params) -> None:
    tiny = replace(reference_params, observer=replace(reference_params.observer,
                                                      inertia_kg_m2=1e-7))
    with pytest.raises(ParamsError, match="observer"):
        build_controller_image(tiny.with_features(FeatureFlag.fcpid_observer()))
    assert build_controller_image(tiny).observer.states == 0  # the paper's FCPID still builds


def test_margins_without_and_with_the_observer(reference_params) -> None:
    """The linear loop as the co-simulation shows it: the tuned PID alone has ample margins;
    the observer's loop is stable, and it loses stability where the co-simulation does (the
    process noise far too high, or the inertia far off)."""
    tuned = replace(reference_params, **TUNED)
    p = tuned.with_features(FeatureFlag.OBSERVER)
    s = scalings(p)
    pid = loop_margins(tuned.with_features(FeatureFlag(0)), s, observer=False)
    assert pid.stable and pid.gain_margin_db > 4.0 and pid.phase_margin_deg > 30.0
    assert loop_margins(p, s, True, 1e4).stable
    assert not loop_margins(p, s, True, 1e6).stable
    assert not loop_margins(p, s, True, 1e4, inertia_scale=2.0).stable


def test_the_rule_relaxes_the_inertia_error_before_it_gives_up(reference_params) -> None:
    """With a gyro delay the stable range shrinks: with the reference's gains one sample of
    delay keeps no pair stable at 30 %, 15 % is kept; two samples only with the inertia
    exact. A loop that no pair keeps stable is refused."""
    delayed = replace(reference_params, **TUNED, observer=replace(
        reference_params.observer, gyro_delay_samples=1)).with_features(FeatureFlag.OBSERVER)
    one = choose_observer_tuning(delayed, scalings(delayed))
    assert one.inertia_error == 0.15 and one.spectral_radius < 1.0
    two = replace(delayed, observer=replace(delayed.observer, gyro_delay_samples=2))
    assert choose_observer_tuning(two, scalings(two)).inertia_error == 0.0
    wild = replace(delayed, kp=40.0)  # a loop the PID alone cannot close
    assert not loop_margins(wild.with_features(FeatureFlag(0)), scalings(wild), False).stable
    with pytest.raises(ParamsError, match="cannot run"):
        choose_observer_tuning(wild, scalings(wild))


TUNED = {"kp": 3.418, "ki": 581.8, "kd": 0.01339, "t_f": 0.000392}
"""The reference axis's gains as ``fcpid tune`` finds them (docs/identification.md)."""


def _with(params: ControllerParams, q: float, scale: float) -> ControllerParams:
    return replace(params, observer=replace(params.observer, process_noise=q,
                                            derivative_scale=scale))


def test_a_loop_stable_sliding_can_ring_in_the_pre_sliding_spring(reference_params) -> None:
    """Two samples of gyro delay with the reference's gains: sliding, the loop with the full
    derivative and q = 1e3 is stable; stuck in the 1500 N·m/rad spring it is not (the
    co-simulation limit-cycled at every reversal). Without the derivative it is stable both
    ways: the pair the rule takes."""
    p = replace(reference_params, **TUNED, observer=replace(
        reference_params.observer, gyro_delay_samples=2)).with_features(FeatureFlag.OBSERVER)
    s = scalings(p)
    full = _with(p, 1e3, 1.0)
    assert spectral_radius(full, s, 1e3) < 1.0
    assert spectral_radius(full, s, 1e3, stiffness_nm_per_rad=1500.0) > 1.0
    tuning = choose_observer_tuning(p, s)
    chosen = _with(p, tuning.process_noise, tuning.derivative_scale)
    for stiffness in (0.0, p.presliding_stiffness_cw, p.presliding_stiffness_ccw):
        assert spectral_radius(chosen, s, tuning.process_noise,
                               stiffness_nm_per_rad=stiffness) < 1.0


def test_the_rule_takes_the_pair_that_overshoots_least_of_those_that_survive(
        reference_params) -> None:
    """On the reference the pair survives 30 % either way, sliding and stuck, and no other
    pair that survives overshoots less in the linear loop's step."""
    p = replace(reference_params, **TUNED).with_features(FeatureFlag.OBSERVER)
    s = scalings(p)
    tuning = choose_observer_tuning(p, s)
    assert tuning.inertia_error == 0.3
    assert tuning.process_noise in PROCESS_NOISE_GRID
    assert tuning.derivative_scale in DERIVATIVE_SCALES
    springs = (0.0, p.presliding_stiffness_cw, p.presliding_stiffness_ccw)

    def worst(q: float, scale: float, inertia_scale: float) -> float:
        return max(spectral_radius(_with(p, q, scale), s, q, inertia_scale, k) for k in springs)

    chosen = _with(p, tuning.process_noise, tuning.derivative_scale)
    assert worst(tuning.process_noise, tuning.derivative_scale, 1.0) \
        == pytest.approx(tuning.spectral_radius)
    assert step_overshoot(chosen, s) == pytest.approx(tuning.step_overshoot)
    for k in (1 / 1.3, 1 / 0.7):
        assert worst(tuning.process_noise, tuning.derivative_scale, k) < 1.0
    for scale in DERIVATIVE_SCALES:
        for q in PROCESS_NOISE_GRID[::4]:
            if step_overshoot(_with(p, q, scale), s) < tuning.step_overshoot:
                assert max(worst(q, scale, k) for k in (1.0, 1 / 1.3, 1 / 0.7)) >= 1.0


def test_the_rule_refuses_a_pair_whose_loop_breaks_with_the_model_off_the_axis(
        reference_params) -> None:
    """On the tuned reference, (1.78e4, ½ of kd) overshoots less than the rule's pair and
    survives the axis 30 % off the model, sliding and stuck; with the model's inertia 30 %
    low (its gain designed for it, the knobs kept) its linear loop is unstable: the check
    that keeps it out."""
    p = replace(reference_params, **TUNED).with_features(FeatureFlag.OBSERVER)
    s = scalings(p)
    tuning = choose_observer_tuning(p, s)
    q = PROCESS_NOISE_GRID[9]
    tempting = _with(p, q, 0.5)
    assert step_overshoot(tempting, s) < tuning.step_overshoot
    springs = (0.0, p.presliding_stiffness_cw, p.presliding_stiffness_ccw)
    for k in (1.0, 1 / 1.3, 1 / 0.7):
        assert max(spectral_radius(tempting, s, q, k, st) for st in springs) < 1.0
    light_model = replace(tempting, observer=replace(
        tempting.observer, inertia_kg_m2=tempting.observer.inertia_kg_m2 * 0.7))
    assert spectral_radius(light_model, s, q, 1 / 0.7) > 1.0
    assert (tuning.process_noise, tuning.derivative_scale) != (q, 0.5)


def test_the_step_overshoot_is_the_loop_s(reference_params) -> None:
    """Without the derivative the observer's loop overshoots more than with half of it; a
    model inertia below the axis's (the axis heavier) overshoots more still."""
    p = replace(reference_params, **TUNED).with_features(FeatureFlag.OBSERVER)
    s = scalings(p)
    none, half = step_overshoot(_with(p, 1e4, 0.0), s), step_overshoot(_with(p, 1e4, 0.5), s)
    assert 0.0 < half < none < 1.0
    assert step_overshoot(_with(p, 1e4, 0.5), s, inertia_scale=1 / 0.7) > half


def test_the_observer_s_derivative_rides_in_its_section_the_pid_s_stays(reference_params
                                                                        ) -> None:
    p = _with(replace(reference_params, **TUNED), 1e4, 0.25)
    pid = build_controller_image(p.with_features(FeatureFlag.pid_baseline()))
    observer = build_controller_image(p.with_features(FeatureFlag.fcpid_observer()))
    # one image runs every preset (a drive switches the flags): the PID's kd stays in the
    # coefficients, the observer's loop gets its share of it
    assert observer.coefficients.kd_t_q23 == pid.coefficients.kd_t_q23
    assert observer.observer.kd_share_q15 == pid.observer.kd_share_q15 == 1 << 13
    assert p.with_features(FeatureFlag.fcpid_observer()).derivative_gain \
        == pytest.approx(TUNED["kd"] / 4)


def test_the_params_file_carries_the_observer_and_reads_it_back(reference_params) -> None:
    observed = replace(reference_params, observer=replace(
        reference_params.observer, inertia_kg_m2=0.02, gyro_bandwidth_hz=41.0,
        gyro_delay_samples=1, process_noise=3162.0, derivative_scale=0.25, model="zoh"))
    text = params_to_toml(observed, "test")
    assert params_from_mapping(parse_toml_text(text, "t.toml")) == observed


@pytest.mark.parametrize("section,problem", [
    ({"gyro_delay_samples": 3}, "observer.gyro_delay_samples"),
    ({"model": "exact"}, "observer.model"),
    ({"inertia_kg_m2": 0.0}, "observer.inertia_kg_m2"),
    ({"actuation_delay_s": 0.002}, "observer.actuation_delay_s"),
])
def test_bad_observer_keys_are_named(reference_params, section: dict, problem: str) -> None:
    text = params_to_toml(reference_params, "test")
    doc = parse_toml_text(text, "t.toml")
    doc["observer"].update(section)
    with pytest.raises(ParamsError, match=problem):
        params_from_mapping(doc)


def test_an_observer_the_figures_cannot_give_stops_only_the_observer(reference_params
                                                                    ) -> None:
    """A zoh model with two samples of gyro delay needs seven states: the PID and FCPID
    images build without an observer; the observer preset is refused by name; and a drive
    refuses to switch the OBSERVER flag on for the image without one."""
    odd = replace(reference_params, observer=replace(reference_params.observer, model="zoh",
                                                     gyro_delay_samples=2))
    image = build_controller_image(odd.with_features(FeatureFlag.pid_baseline()))
    assert image.observer.states == 0
    with pytest.raises(ParamsError, match="gyro_delay_samples"):
        build_controller_image(odd.with_features(FeatureFlag.fcpid_observer()))


def test_the_rule_never_picks_a_gain_that_does_not_fit(reference_params) -> None:
    heavy = replace(reference_params, **TUNED, observer=replace(reference_params.observer,
                                                                inertia_kg_m2=0.03))
    p = heavy.with_features(FeatureFlag.OBSERVER)
    tuning = choose_observer_tuning(p, scalings(p))
    build_controller_image(_with(p, tuning.process_noise, tuning.derivative_scale))
