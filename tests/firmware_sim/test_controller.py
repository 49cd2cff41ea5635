"""The FCPID tick: behaviour of each addition, the inlined arithmetic, and the float oracle."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim import fixedpoint as fx
from firmware_sim.controller import FcpidController, variable_integral_alpha
from firmware_sim.friction_q15 import transition_ticks_q16
from firmware_sim.tick_fast import FastFcpidController
from host.design import SegmentFrictionModel, stribeck_magnitude
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.image import ControllerImage, FeatureFlag
from protocol.modes import ControlMode
from protocol.scaling import ALPHA_ONE, INT32_MAX, INT32_MIN
from tools.fixed_vs_float import compare_controller, compare_feedforward, vector_runs

SPEED, POSITION, TORQUE, DISABLED = (int(ControlMode.SPEED), int(ControlMode.POSITION),
                                     int(ControlMode.TORQUE), int(ControlMode.DISABLED))


def image_with(params: ControllerParams, features: FeatureFlag, **changes) -> ControllerImage:
    return build_controller_image(replace(params.with_features(features), **changes))


q31 = st.integers(INT32_MIN, INT32_MAX)


@pytest.mark.parametrize("controller", [FcpidController, FastFcpidController],
                         ids=["reference", "fast"])
@settings(max_examples=200, deadline=None)
@given(inputs=st.lists(st.tuples(q31, st.sampled_from([SPEED, POSITION]), q31,
                                 st.integers(-(1 << 62), 1 << 62)), min_size=1, max_size=30))
def test_the_tick_arithmetic_matches_the_primitives(fcpid_image: ControllerImage, inputs: list,
                                                    controller: type[FcpidController]) -> None:
    c = fcpid_image.coefficients
    ctl = controller(fcpid_image)
    tlim = c.torque_limit_q31
    for gyro, mode, ref, pos in inputs:
        cmd = ctl.tick(gyro, mode, ref, pos)
        assert ctl.e_q31 == fx.q31_sub(ctl.r_q31, gyro)
        assert -c.speed_limit_q31 <= ctl.r_q31 <= c.speed_limit_q31
        assert ctl.u_p_q31 == fx.mul_shift_sat32(c.kp_q23, ctl.e_q31, 23)
        assert ctl.alpha_q15 == variable_integral_alpha(fx.abs_sat32(ctl.e_q31),
                                                        c.lambda1_q31, c.lambda2_q31)
        assert -tlim <= ctl.u_pid_q31 <= tlim
        total = fx.clamp(ctl.u_pid_q31 + fx.q15_to_q31(ctl.ff_q15), -tlim, tlim)
        assert cmd == fx.q31_to_q15(total)
        assert abs(ctl.integ_q47) <= tlim << 16


def test_pid_baseline_is_eq13(pid_image: ControllerImage) -> None:
    """Constant error e: u(n) = Kp e + Ki T (n+1) e + (Kd/T)(e(n) - e(n-1)), e(-1) = 0."""
    s = pid_image.header.scalings
    c = pid_image.coefficients
    ctl = FcpidController(pid_image)
    ref = s.speed_to_q31(0.01)
    for n in range(5):
        ctl.tick(0, SPEED, ref)
        kp = c.kp_q23 / (1 << 23)
        ki_t = c.ki_t_q23 / (1 << 23)
        kd_t = c.kd_t_q23 / (1 << 23)
        expected = ref * (kp + ki_t * (n + 1) + (kd_t if n == 0 else 0.0))
        assert ctl.u_pid_q31 == pytest.approx(expected, abs=2)
        assert ctl.ff_q15 == 0 and ctl.u_g_q31 == 0 and ctl.alpha_q15 == ALPHA_ONE


def test_static_zone_then_stribeck_after_start_up(fcpid_image: ControllerImage,
                                                 reference_params: ControllerParams) -> None:
    s = fcpid_image.header.scalings
    ctl = FcpidController(fcpid_image)
    ref = s.speed_to_q31(math.radians(0.2))
    ctl.tick(0, SPEED, ref)
    u_in = s.torque_from_q31(abs(ctl.u_pid_q31))
    model = SegmentFrictionModel(reference_params.cw, reference_params.f_yh,
                                 reference_params.lambda_j)
    t_yh_ticks = ctl.t_yh_q16 / (1 << 16)
    expected = min(max(model.t_yh(u_in), reference_params.t_yh_min_s),
                   reference_params.t_yh_max_s) / s.period_s
    assert t_yh_ticks == pytest.approx(expected, abs=2 ** -15)
    ffs = [ctl.ff_q15]
    statics = [ctl.static_active]
    for _ in range(int(t_yh_ticks) + 5):
        ctl.tick(0, SPEED, ref)
        ffs.append(ctl.ff_q15)
        statics.append(ctl.static_active)
    n_static = int(t_yh_ticks) + 1  # ticks 0..floor(t_yh) are static (0 <= t <= t_yh)
    assert ffs[0] == 0  # M_sta(0) = 0
    assert all(statics[:n_static]) and not any(statics[n_static:])
    assert ffs[:n_static] == sorted(ffs[:n_static])  # the sigmoid rises monotonically
    f_max_q15 = fcpid_image.coefficients.cw.f_max_q15
    assert ffs[n_static - 1] <= f_max_q15
    # after the switch: eq 7 at the estimated speed, well below f_max at 0.2 deg/s
    w_est = s.speed_from_q31(ctl.r_est_q31)
    assert s.torque_from_q15(ffs[-1]) == pytest.approx(model.m_dyna(w_est), abs=2e-4)


def test_reversal_restarts_static_zone_with_ccw_parameters(fcpid_image: ControllerImage) -> None:
    s = fcpid_image.header.scalings
    ctl = FcpidController(fcpid_image)
    ref = s.speed_to_q31(0.01)
    for _ in range(200):
        ctl.tick(ref, SPEED, ref)
    assert not ctl.static_active and ctl.ff_q15 > 0
    ctl.tick(ref, SPEED, -ref)
    # until the estimated speed passes zero the old direction is still compensated
    assert ctl.r_est_q31 > 0 and ctl.ff_q15 > 0 and not ctl.static_active
    while ctl.r_est_q31 > 0:
        ctl.tick(-ref, SPEED, -ref)
    assert ctl.static_active and ctl.static_ticks == 1 and ctl.ff_q15 == 0
    for _ in range(300):
        ctl.tick(-ref, SPEED, -ref)
    expected = -stribeck_magnitude(fcpid_image.design.ccw, 0.01)
    assert s.torque_from_q15(ctl.ff_q15) == pytest.approx(expected, abs=2e-4)


def test_zero_reference_gives_no_feedforward(fcpid_image: ControllerImage) -> None:
    ctl = FcpidController(fcpid_image)
    for _ in range(50):
        ctl.tick(12345, SPEED, 0)
        assert ctl.ff_q15 == 0 and not ctl.static_active


@pytest.mark.parametrize("flag,field,neutral", [
    (FeatureFlag.FEEDFORWARD, "ff_q15", 0),
    (FeatureFlag.STATIC_ZONE, "static_active", False),
    (FeatureFlag.VARIABLE_INTEGRAL, "alpha_q15", ALPHA_ONE),
    (FeatureFlag.ACCEL_FEEDBACK, "u_g_q31", 0),
])
def test_each_addition_switches_off_independently(reference_params: ControllerParams,
                                                  flag: FeatureFlag, field: str,
                                                  neutral: object) -> None:
    from firmware_sim.vectors import read_vector
    from tools.fixed_vs_float import VECTORS

    inputs = read_vector(VECTORS / "fcpid__reversals.csv").inputs
    on = FcpidController(image_with(reference_params, FeatureFlag.fcpid()))
    off = FcpidController(image_with(reference_params, FeatureFlag.fcpid() & ~flag))
    seen_on = set()
    for inp in inputs:
        on.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref)
        off.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref)
        seen_on.add(getattr(on, field))
        assert getattr(off, field) == neutral
    assert seen_on - {neutral}, f"{field} never active with {flag.name} on"


def test_incomplete_derivative_filters_the_kick(reference_params: ControllerParams) -> None:
    raw = FcpidController(image_with(reference_params, FeatureFlag(0)))
    filt = FcpidController(image_with(reference_params, FeatureFlag.INCOMPLETE_DERIVATIVE))
    ref = raw.image.header.scalings.speed_to_q31(0.05)
    raw.tick(0, SPEED, ref)
    filt.tick(0, SPEED, ref)
    alpha_d = reference_params.t_f / (reference_params.t_f + reference_params.period_s)
    assert filt.u_d_q31 == pytest.approx(raw.u_d_q31 * (1 - alpha_d), rel=1e-6)
    first = filt.u_d_q31
    raw.tick(0, SPEED, ref)
    filt.tick(0, SPEED, ref)
    assert raw.u_d_q31 == 0  # eq 13: the kick lasts one tick
    assert filt.u_d_q31 == pytest.approx(first * alpha_d, rel=1e-6)  # eq 16: it decays


def test_anti_windup_holds_the_integrator_at_the_limit(reference_params: ControllerParams
                                                       ) -> None:
    aw = FcpidController(image_with(reference_params, FeatureFlag.ANTI_WINDUP))
    wind = FcpidController(image_with(reference_params, FeatureFlag(0)))
    s = aw.image.header.scalings
    ref = s.speed_to_q31(1.0)
    for _ in range(3000):
        aw.tick(0, SPEED, ref)
        wind.tick(0, SPEED, ref)
    tlim = aw.image.coefficients.torque_limit_q31
    assert aw.cmd_q15 == wind.cmd_q15 == tlim >> 16
    assert aw.u_i_q31 <= tlim
    assert wind.u_i_q31 == INT32_MAX  # saturates at the format's range, never wraps
    # once the error reverses, the anti-windup controller leaves saturation first
    n_aw = n_wind = None
    overshoot = ref + s.speed_to_q31(0.01)  # small reversed error: P alone cannot unsaturate
    for n in range(2000):
        # tick 0 carries the one-tick derivative kick of the error step; look from tick 1
        if aw.tick(overshoot, SPEED, ref) < tlim >> 16 and n_aw is None and n > 0:
            n_aw = n
        if wind.tick(overshoot, SPEED, ref) < tlim >> 16 and n_wind is None and n > 0:
            n_wind = n
    assert n_aw is not None and n_wind is not None
    assert n_aw + 100 < n_wind, (n_aw, n_wind)


def test_acceleration_feedback_follows_eq17(reference_params: ControllerParams) -> None:
    image = image_with(reference_params, FeatureFlag.ACCEL_FEEDBACK, tau_g=1e-3)
    s = image.header.scalings
    c = image.coefficients
    ctl = FcpidController(image)
    ctl.tick(0, SPEED, 0)
    dw = s.speed_to_q31(0.005)  # |w| <= omega_g, large acceleration
    ctl.tick(dw, SPEED, 0)
    tg = fx.mul_shift_sat32(c.tau_g_t_q23, dw, 23)
    assert tg >= c.a_g_q31 and ctl.u_g_q31 == tg - c.a_g_q31
    ctl.tick(dw + 10, SPEED, 0)  # tiny acceleration: inside the dead band
    assert ctl.u_g_q31 == 0
    fast = s.speed_to_q31(0.5)
    ctl.tick(fast, SPEED, 0)  # |w| > omega_g: switched off to keep the response fast
    assert ctl.u_g_q31 == 0


def test_position_loop_commands_speed_towards_the_target(fcpid_image: ControllerImage) -> None:
    s = fcpid_image.header.scalings
    ctl = FcpidController(fcpid_image)
    target = s.angle_to_units(math.radians(0.01))
    ctl.tick(0, POSITION, 0, target)
    kpos = fcpid_image.coefficients.kpos_t_q31 / (1 << 31) / s.period_s
    assert s.speed_from_q31(ctl.r_q31) == pytest.approx(kpos * math.radians(0.01), rel=1e-3)
    ctl.tick(0, POSITION, 0, s.angle_to_units(10.0))
    assert ctl.r_q31 == fcpid_image.coefficients.speed_limit_q31


def test_torque_and_disabled_modes(fcpid_image: ControllerImage) -> None:
    ctl = FcpidController(fcpid_image)
    limit = fcpid_image.coefficients.torque_limit_q31 >> 16
    assert ctl.tick(0, TORQUE, 1000) == 1000
    assert ctl.tick(0, TORQUE, 40000) == limit
    assert ctl.tick(0, TORQUE, -40000) == -limit
    ctl.tick(0, SPEED, 1 << 24)
    assert ctl.integ_q47 != 0
    assert ctl.tick(0, DISABLED, 1 << 24) == 0
    assert ctl.integ_q47 == 0 and not ctl.primed


def test_transition_time_clamps() -> None:
    assert transition_ticks_q16(0, 1 << 20, 1 << 16, 100 << 16) == 100 << 16
    assert transition_ticks_q16(INT32_MAX, 1 << 16, 2 << 16, 100 << 16) == 2 << 16


def test_feedforward_matches_float_model(fcpid_image: ControllerImage,
                                         reference_params: ControllerParams) -> None:
    result = compare_feedforward(fcpid_image, reference_params, samples=20_000, seed=3)
    assert result.within_tolerance, result.worst_case


@pytest.mark.parametrize("name", ["fcpid", "pid", "presliding", "presliding_tight"])
def test_whole_controller_within_derived_bound_of_float(name: str,
                                                        reference_params: ControllerParams
                                                        ) -> None:
    from protocol.image import parse_image
    from tools.fixed_vs_float import VECTORS
    from tools.gen_vectors import vector_params

    image = parse_image((VECTORS / f"{name}.fcpimg").read_bytes())
    result = compare_controller(image, vector_params(reference_params)[name][0],
                                vector_runs(name))
    assert result.compared_ticks > 0.99 * result.ticks
    assert result.within_bound, result


def test_same_inputs_same_state(fcpid_image: ControllerImage) -> None:
    from firmware_sim.vectors import read_vector
    from tools.fixed_vs_float import VECTORS

    inputs = read_vector(VECTORS / "fcpid__square.csv").inputs
    a, b = FcpidController(fcpid_image), FcpidController(fcpid_image)
    for inp in inputs:
        assert a.tick(inp.gyro_q31, inp.mode, inp.ref) == b.tick(inp.gyro_q31, inp.mode, inp.ref)
    assert a.state() == b.state()


def test_position_mode_feedforward_follows_the_trajectory_speed(
        fcpid_image: ControllerImage) -> None:
    """Fig. 1b: the friction model sees the reference, never the position loop's output."""
    s = fcpid_image.header.scalings
    ctl = FcpidController(fcpid_image)
    v = s.speed_to_q31(0.01)
    signs = set()
    for n in range(300):
        # a measured speed that makes the position loop's output swing through zero
        gyro = v + (-s.speed_to_q31(0.5) if (n // 20) % 2 else s.speed_to_q31(0.5))
        ctl.tick(gyro, POSITION, v, v * n)
        signs.add((ctl.r_q31 > 0) - (ctl.r_q31 < 0))
        if n > 10:
            assert ctl.ff_q15 > 0
    assert signs >= {1, -1}  # r did change sign; the feed-forward did not follow it


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-(1 << 26), 1 << 26), min_size=1, max_size=200),
       st.integers(1 << 20, INT32_MAX >> 2), st.integers(0, 300 << 23))
def test_presliding_step_stays_bounded_and_moves_with_the_travel(travel: list[int],
                                                                  bound: int, k: int) -> None:
    from firmware_sim.friction_q15 import presliding_step_q31
    from host.image_builder import presliding_shape_table

    shape = presliding_shape_table(1.0, 129)
    state = 0
    for dx in travel:
        new = presliding_step_q31(state, dx, bound, k, shape)
        assert -bound <= new <= bound
        # the state never moves against the travel (Dahl's law is monotonic in x)
        assert (new - max(-bound, min(bound, state))) * dx >= 0
        state = new


def test_presliding_matches_dahls_law_in_float(reference_params: ControllerParams) -> None:
    """The integer step against host.design.dahl_step over a reversal, exponent 1: the
    shape table is exact there, so they agree to the rounding of the bound's Q15 LUT."""
    from firmware_sim.friction_q15 import presliding_step_q31, stribeck_q15
    from host.design import dahl_step

    image = image_with(reference_params, FeatureFlag.fcpid_presliding())
    s = image.header.scalings
    c = image.coefficients
    fixed, floating = 0, 0.0
    lsb = s.torque_fs_nm / (1 << 15)
    for n in range(600):
        w = 0.004 if n < 300 else -0.004  # rad/s: a reversal halfway
        w_q31 = s.speed_to_q31(w)
        d, table, friction = ((c.cw, image.stribeck_cw, reference_params.cw) if w > 0 else
                              (c.ccw, image.stribeck_ccw, reference_params.ccw))
        bound = stribeck_q15(table, d, abs(w_q31)) << 16
        fixed = presliding_step_q31(fixed, w_q31, bound, d.presliding_k_q23,
                                    image.presliding_shape)
        stiffness = (reference_params.presliding_stiffness_cw if w > 0
                     else reference_params.presliding_stiffness_ccw)
        floating = dahl_step(floating, s.speed_from_q31(w_q31) * s.period_s,
                             stribeck_magnitude(friction, abs(w)), stiffness, 1.0)
        assert abs(fixed / (1 << 31) * s.torque_fs_nm - floating) < 3 * lsb, n


def test_presliding_replaces_the_static_zone_and_is_continuous_through_reversals(
        reference_params: ControllerParams) -> None:
    """The paper's static zone restarts the feed-forward from 0 at every reversal; this state
    moves on from where it is: no tick moves it further than Dahl's law allows for that
    tick's travel (the gain times the estimated speed, at full shape) plus what the bound
    itself moved (eq 7 at the estimated speed), at any speed."""
    from firmware_sim.vectors import read_vector
    from tools.fixed_vs_float import VECTORS

    image = image_with(reference_params, FeatureFlag.fcpid_presliding())
    c = image.coefficients
    k = max(c.cw.presliding_k_q23, c.ccw.presliding_k_q23)
    ctl = FcpidController(image)
    last, moved, last_bound = 0, 0, 0
    for inp in read_vector(VECTORS / "presliding__speeds.csv").inputs:
        ctl.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref)
        assert not ctl.static_active
        w = ctl.r_est_q31
        bound = abs(ctl.feedforward_q15(1 if w >= 0 else -1, w, None, 0))
        allowed = ((k * abs(w)) >> 23 >> 16) + abs(bound - last_bound) + 1
        last_bound = bound
        assert abs(ctl.ff_q15 - last) <= allowed
        moved = max(moved, abs(ctl.ff_q15 - last))
        last = ctl.ff_q15
    assert moved > 0


@pytest.mark.parametrize("speed_rad_s", [0.0005, 0.001, 0.004])
def test_presliding_reverses_without_a_jump_between_unequal_directions(
        reference_params: ControllerParams, speed_rad_s: float) -> None:
    """Table 1's ccw friction is higher than its cw friction: a state resting on the ccw bound
    is beyond the cw one. At the reversal it must move on from there by Dahl's law, never be
    clamped to the new direction's bound in one tick. Only while the state rides the bound of
    its direction of travel may it follow the bound's own change."""
    image = image_with(reference_params, FeatureFlag.fcpid_presliding())
    s = image.header.scalings
    c = image.coefficients
    k = max(c.cw.presliding_k_q23, c.ccw.presliding_k_q23)
    ctl = FcpidController(image)
    last_ff, last_w, last_bound = 0, 0, 0
    reversal_moves = []
    for n in range(16_000):
        ref = s.speed_to_q31(-speed_rad_s if n < 8000 else speed_rad_s)
        ctl.tick(ref, SPEED, ref)
        w = ctl.r_est_q31
        bound = abs(ctl.feedforward_q15(1 if w >= 0 else -1, w, None, 0))
        step = ((k * abs(w)) >> 23 >> 16) + 1
        same_way = (w > 0) == (last_w > 0)
        allowed = step + (abs(bound - last_bound) if same_way else 0)
        assert abs(ctl.ff_q15 - last_ff) <= allowed, n
        if 8000 <= n < 8400:
            reversal_moves.append(ctl.ff_q15 - last_ff)
        last_ff, last_w, last_bound = ctl.ff_q15, w, bound
    assert max(reversal_moves) > 0  # the state did move towards cw through the reversal
    assert ctl.ff_q15 > 0  # it did reach the cw side


def test_presliding_holds_still_once_the_reference_is_zero(
        reference_params: ControllerParams) -> None:
    """The G_q lag's integer rounding stalls r_est a few LSB from zero after a move; that is no
    travel, so the state stays where the move left it however long the axis holds."""
    image = image_with(reference_params, FeatureFlag.fcpid_presliding())
    s = image.header.scalings
    ctl = FcpidController(image)
    for n in range(3000):
        ref = s.speed_to_q31(0.002) if n < 1000 else 0
        ctl.tick(ref, SPEED, ref)
    held = ctl.ps_q31
    assert ctl.r_est_q31 != 0  # the lag did stall short of zero
    for _ in range(20_000):
        ctl.tick(0, SPEED, 0)
    assert ctl.ps_q31 == held


def test_presliding_reaches_full_friction_in_a_time_that_scales_as_a_to_the_minus_half(
        reference_params: ControllerParams) -> None:
    """From rest under a constant reference acceleration a, the state has travelled the
    pre-sliding range when x = a·t²/2 reaches it: the time to 90 % of the bound scales as
    a**-1/2 (eq 12's law, with lambda_J = sqrt(2·J·x_90) for u_in = J·a)."""
    image = image_with(reference_params, FeatureFlag.fcpid_presliding(),
                       loop_bandwidth_hz=1e3)  # G_q as good as instant: the travel is the ref's
    s = image.header.scalings
    times = {}
    for accel in (0.05, 0.2):  # rad/s²
        ctl = FcpidController(image)
        for n in range(1, 20_000):
            w = accel * n * s.period_s
            ctl.tick(s.speed_to_q31(w), SPEED, s.speed_to_q31(w))
            bound = stribeck_magnitude(reference_params.cw, w)
            if s.torque_from_q15(ctl.ff_q15) >= 0.9 * bound:
                times[accel] = n * s.period_s
                break
    assert times[0.05] / times[0.2] == pytest.approx(2.0, rel=0.1)
