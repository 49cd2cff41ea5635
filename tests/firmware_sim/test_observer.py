"""The friction observer in the tick (firmware_sim/controller.py): it estimates a friction it
is not told, its estimate is bounded, it takes the integral's place, resets with the loop, and
stays within the float model's reach in a closed loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.controller import FcpidController
from host.design import FloatFcpid
from host.image_builder import build_controller_image
from host.observer_model import observer_model
from host.params import ControllerParams
from protocol.image import FeatureFlag, ObserverCoefficients
from protocol.modes import ControlMode
from protocol.scaling import INT32_MAX, INT32_MIN

SPEED, POSITION, TORQUE, DISABLED = (int(ControlMode.SPEED), int(ControlMode.POSITION),
                                     int(ControlMode.TORQUE), int(ControlMode.DISABLED))


class RigidAxis:
    """The observer's forward model as a plant: the rigid axis, the gyro's lag and delay as
    the params say, and a constant torque ``friction`` (N·m) against the command: what the
    observer must find without being told."""

    def __init__(self, params: ControllerParams, friction_nm: float) -> None:
        self.p = params
        self.w = 0.0
        self.g = 0.0
        self.friction = friction_nm
        self.lag = math.exp(-2 * math.pi * params.observer.gyro_bandwidth_hz * params.period_s)
        self.delayed = [0.0] * params.observer.gyro_delay_samples

    def step(self, torque_nm: float) -> None:
        t, j = self.p.period_s, self.p.observer.inertia_kg_m2
        if self.delayed:
            self.delayed = [self.g, *self.delayed[:-1]]
        self.g = self.lag * self.g + (1 - self.lag) * self.w
        self.w += t / j * (torque_nm - self.friction)

    def gyro_q31(self) -> int:
        seen = self.delayed[-1] if self.delayed else self.g
        q = round(seen / self.p.speed_fs_rad_s * 2 ** 31)
        return max(INT32_MIN, min(INT32_MAX, q))


def observer_params(reference_params: ControllerParams, **observer) -> ControllerParams:
    return replace(reference_params.with_features(FeatureFlag.OBSERVER),
                   observer=replace(reference_params.observer, **observer))


def run(ctl: FcpidController, axis: RigidAxis, ticks: int, ref_rad_s: float = 0.0,
        mode: int = SPEED) -> list[float]:
    s = ctl.image.header.scalings
    estimates = []
    ref = round(ref_rad_s / s.speed_fs_rad_s * 2 ** 31)
    for _ in range(ticks):
        cmd = ctl.tick(axis.gyro_q31(), mode, ref)
        axis.step(cmd * s.torque_fs_nm / 32768)
        estimates.append(s.torque_from_q31(ctl.obs_q31))
    return estimates


@pytest.mark.parametrize("friction_nm", [0.05, -0.2, 0.3])
def test_the_estimate_converges_on_a_friction_it_is_not_told(reference_params, friction_nm
                                                             ) -> None:
    """A constant friction the image knows nothing of: the estimate settles on it (within a
    few Q15 LSB: the command is Q15) and the shaft holds the reference."""
    params = observer_params(reference_params)
    ctl = FcpidController(build_controller_image(params))
    axis = RigidAxis(params, friction_nm)
    estimates = run(ctl, axis, 2000, ref_rad_s=0.01)
    lsb = params.torque_fs_nm / 32768
    assert abs(estimates[-1] - friction_nm) < 3 * lsb
    assert abs(axis.w - 0.01) < 1e-4
    assert ctl.integ_q47 == 0  # the PID's integral takes no part


def test_the_estimate_never_exceeds_its_bound(reference_params) -> None:
    """A friction beyond anything identified (a jammed axis): the estimate stops at the
    bound, the integral stays out, the command saturates but nothing winds up: once the jam
    is gone the estimate comes back within the bound's distance at once."""
    params = observer_params(reference_params)
    image = build_controller_image(params)
    bound = image.header.scalings.torque_from_q31(image.observer.bound_q31)
    ctl = FcpidController(image)
    axis = RigidAxis(params, 1.4)
    estimates = run(ctl, axis, 1500, ref_rad_s=0.01)
    assert max(abs(e) for e in estimates) <= bound + 1e-9
    assert estimates[-1] == pytest.approx(bound)
    axis.friction = 0.1
    axis.w = axis.g = 0.0
    later = run(ctl, axis, 800, ref_rad_s=0.01)
    assert abs(later[-1] - 0.1) < 0.01


def test_the_observer_resets_with_the_loop(reference_params) -> None:
    params = observer_params(reference_params)
    ctl = FcpidController(build_controller_image(params))
    axis = RigidAxis(params, 0.2)
    run(ctl, axis, 500, ref_rad_s=0.01)
    assert ctl.obs_q31 != 0 and any(ctl.obs_x)
    ctl.tick(axis.gyro_q31(), DISABLED, 0)
    assert ctl.obs_q31 == 0 and not any(ctl.obs_x) and ctl.obs_u_prev_q31 == 0
    ctl.tick(axis.gyro_q31(), TORQUE, 1000)
    assert ctl.obs_q31 == 0 and not any(ctl.obs_x)
    # on the loop's first tick the speed states start at the gyro's reading
    gyro = 12345678
    ctl.tick(gyro, SPEED, gyro)
    o = ctl.image.observer
    speeds = [i for i in range(o.states) if o.start_mask >> i & 1]
    assert speeds and all(ctl.obs_x[i] != 0 for i in speeds)


def test_the_flag_decides_and_without_it_nothing_changes(reference_params) -> None:
    """The observer section is in every image; without the flag the tick is the one it was
    (its integral runs, no estimate), bit for bit against an image without the section."""
    params = reference_params.with_features(FeatureFlag.fcpid())
    image = build_controller_image(params)
    bare = replace(image, observer=ObserverCoefficients(), _encoded=b"")
    a, b = FcpidController(image), FcpidController(bare)
    rng = np.random.default_rng(3)
    for k in range(600):
        gyro = int(rng.integers(-2 ** 24, 2 ** 24))
        ref = 2 ** 23 if (k // 100) % 2 else -2 ** 23
        assert a.tick(gyro, SPEED, ref) == b.tick(gyro, SPEED, ref)
        assert a.obs_q31 == 0
    assert a.integ_q47 != 0


def test_the_observer_s_loop_runs_the_observer_s_derivative(reference_params) -> None:
    """One image, the flags switched as a drive does: with OBSERVER the derivative term is
    the observer section's gain (here none), without it the PID's, whatever the section."""
    params = replace(observer_params(reference_params), observer=replace(
        reference_params.observer, derivative_scale=0.0))
    image = build_controller_image(params)
    assert image.observer.kd_share_q15 == 0 < image.coefficients.kd_t_q23
    pid = replace(image, coefficients=replace(image.coefficients,
                                              flags=int(FeatureFlag.pid_baseline())),
                  _encoded=b"")
    for img, derivative in ((image, False), (pid, True)):
        ctl = FcpidController(img)
        ctl.tick(0, SPEED, 0)
        ctl.tick(0, SPEED, 2 ** 24)  # a step of the error: only a derivative reacts at once
        assert (ctl.u_d_q31 != 0) == derivative


def test_a_written_derivative_gain_reaches_the_observer_s_loop_by_its_share(reference_params
                                                                           ) -> None:
    """The section holds a share, not a gain: a drive's written kd_t (a retuning) scales the
    observer's derivative as it does the PID's."""
    params = replace(observer_params(reference_params), observer=replace(
        reference_params.observer, derivative_scale=0.5))
    image = build_controller_image(params)
    retuned = replace(image, coefficients=replace(
        image.coefficients, kd_t_q23=2 * image.coefficients.kd_t_q23), _encoded=b"")
    kicks = []
    for img in (image, retuned):
        ctl = FcpidController(img)
        ctl.tick(0, SPEED, 0)
        ctl.tick(0, SPEED, 2 ** 24)
        kicks.append(ctl.u_d_q31)
    full = (image.coefficients.kd_t_q23 * 2 ** 24 + (1 << 22)) >> 23
    assert kicks[0] == pytest.approx(full / 2, abs=2) and kicks[1] == pytest.approx(full, abs=2)


def test_position_mode_runs_the_observer_too(reference_params) -> None:
    params = observer_params(reference_params)
    ctl = FcpidController(build_controller_image(params))
    axis = RigidAxis(params, 0.15)
    run(ctl, axis, 1500, mode=POSITION)
    assert abs(params.torque_fs_nm * ctl.obs_q31 / 2 ** 31 - 0.15) < 0.005


@pytest.mark.parametrize("model,delay", [("forward", 0), ("forward", 2), ("zoh", 0),
                                         ("zoh", 1)])
def test_every_model_settles_on_the_friction(reference_params, model: str, delay: int
                                             ) -> None:
    params = observer_params(reference_params, model=model, gyro_delay_samples=delay)
    names = observer_model(params.observer, build_controller_image(params).header.scalings
                           ).names
    assert len(names) == (4 if model == "forward" else 5) + delay
    ctl = FcpidController(build_controller_image(params))
    axis = RigidAxis(params, 0.12)
    estimates = run(ctl, axis, 3000, ref_rad_s=0.02)
    assert abs(estimates[-1] - 0.12) < 0.003


@settings(max_examples=25, deadline=None)
@given(friction=st.floats(-0.3, 0.3), ref=st.floats(-0.5, 0.5), seed=st.integers(0, 999))
def test_fixed_and_float_observers_agree_in_a_closed_loop(reference_params, friction: float,
                                                          ref: float, seed: int) -> None:
    """The image and the float design model, each closing its own loop around the same axis
    with the same gyro noise: the commands stay within a few Q15 LSB (the command's own
    rounding enters the observer, which the float one does not have; docs/controller.md,
    "Fixed vs float", derives the bound)."""
    params = observer_params(reference_params)
    image = build_controller_image(params)
    s = image.header.scalings
    fixed, float_ctl = FcpidController(image), FloatFcpid(params)
    axes = (RigidAxis(params, friction), RigidAxis(params, friction))
    rng = np.random.default_rng(seed)
    lsb = s.torque_fs_nm / 32768
    ref_q31 = round(ref / s.speed_fs_rad_s * 2 ** 31)
    worst = 0.0
    for _ in range(1500):
        noise = rng.normal(0.0, 3.5e-5)
        axes[0].g += noise
        axes[1].g += noise
        cmd = fixed.tick(axes[0].gyro_q31(), SPEED, ref_q31) * lsb
        gyro_float = axes[1].gyro_q31() * s.speed_fs_rad_s / 2 ** 31
        u = float_ctl.tick(gyro_float, SPEED, ref_q31 * s.speed_fs_rad_s / 2 ** 31)
        axes[0].g -= noise
        axes[1].g -= noise
        axes[0].step(cmd)
        axes[1].step(u)
        worst = max(worst, abs(cmd - u))
    assert worst <= 8 * lsb


def test_the_closed_loop_difference_stays_within_the_derived_bound() -> None:
    """tools/fixed_vs_float.py's observer section: measured against its derived bound, and
    the bound's terms as docs/controller.md states them."""
    from tools.fixed_vs_float import compare_observer, observer_params

    params = observer_params()
    result = compare_observer(build_controller_image(params), params, seeds=2)
    assert result.within_bound
    terms = result.bound_terms
    assert 1.0 < terms["command_error_gain"] < 10.0
    assert terms["observer_states_nm"] < 0.01 * terms["bound_nm"]


def test_held_at_rest_the_observer_takes_its_slow_gain(reference_params, monkeypatch
                                                       ) -> None:
    """No speed commanded and no base motion estimated: the rest gain corrects the states;
    any commanded speed, or a moving base, and the full gain does."""
    params = observer_params(reference_params)
    image = build_controller_image(params)
    o = image.observer
    assert o.rest_gain_q23 != o.gain_q23
    used: list[tuple[int, ...]] = []
    correct = FcpidController._observer_correct

    def spy(self, gyro_q31: int, gain: tuple[int, ...]) -> int:
        used.append(gain)
        return correct(self, gyro_q31, gain)

    monkeypatch.setattr(FcpidController, "_observer_correct", spy)
    n = o.states
    for mode, ref, base, gain in ((SPEED, 0, 0, o.rest_gain_q23), (SPEED, 1000, 0, o.gain_q23),
                                  (SPEED, 0, 5000, o.gain_q23),
                                  (POSITION, 0, 0, o.rest_gain_q23),
                                  (POSITION, 1000, 0, o.gain_q23)):
        ctl = FcpidController(image)
        ctl.tick(12345, mode, ref, 0, base)
        assert used[-1] == gain[:n], (mode, ref, base)
