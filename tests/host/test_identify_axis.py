"""Identification's inertia and gyro-lag tests (host/identification/axis.py, tests 6 and 7):
the fits on synthetic axes, the params' observer figures, and the tests on the embedded
emulator."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.platform.config import load_platform
from host.client import DriveError
from host.identification.axis import (
    first_order_hold_lag,
    gyro_lag_fit,
    inertia_fit,
    torque_double_integral,
)
from host.identification.identifier import Identifier
from host.identification.options import AxisTestError, IdentifyOptions
from host.identification.report import axis_errors, observer_design, params_toml
from host.identification.result import Identification
from host.image_builder import build_controller_image, quantized_header
from host.observer_design import choose_observer_tuning
from host.params import ControllerParams, ObserverParams, params_from_mapping
from host.sequence import Rig, RunTrace
from protocol.image import FeatureFlag
from protocol.tomlschema import parse_toml_text
from workbench.cosim_tuning import ziegler_nichols
from workbench.embedded import EmbeddedEmulator
from workbench.platform_truth import axis_truth

PERIOD_S = 1e-3
COUNT_RAD = 2.0 * math.pi / (1 << 20)
"""The reference encoder's count."""
SUB_STEPS = 40
"""Sub-steps per period of the synthetic torque-driven axis (each exact)."""


def _held_torque_axis(command_nm: np.ndarray, inertia: float, coulomb: float,
                      viscous: float, delay_s: float, speed0: float) -> np.ndarray:
    """The angle at each sample of a rigid axis J·w' = u(t - delay) - c - b·w sliding one way
    (exact per sub-step: a held torque on a viscous axis is an exponential), command k held
    from ``delay_s`` after sample k, starting at ``speed0``."""
    whole, fraction = divmod(delay_s, PERIOD_S)
    shifted = np.concatenate([np.zeros(int(whole)), command_nm])[:len(command_nm)]
    angle, speed = 0.0, speed0
    out = np.empty(len(command_nm))

    def hold(torque: float, duration: float) -> None:
        nonlocal angle, speed
        h = duration / SUB_STEPS
        decay = math.exp(-viscous * h / inertia)
        for _ in range(SUB_STEPS):
            final = (torque - coulomb) / viscous
            angle += final * h + (speed - final) * (inertia / viscous) * (1.0 - decay)
            speed = final + (speed - final) * decay

    previous = 0.0
    for k, torque in enumerate(shifted):
        out[k] = angle
        hold(previous, fraction)
        hold(torque, PERIOD_S - fraction)
        previous = torque
    return out


def _steps_command(inertia: float, coulomb: float, viscous: float, speed: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Torque for the test's speed steps on an axis: friction at the mean speed plus J times
    ±8 rad/s² for 50 ms, held 0.1 s, three times, with noise like a speed loop's."""
    accel = np.concatenate([np.full(50, 8.0), np.zeros(100), np.full(50, -8.0),
                            np.zeros(100)] * 3)
    command = coulomb + viscous * speed + inertia * accel
    return command + rng.normal(0.0, 3e-4, len(command))


def test_the_torque_s_double_integral_is_exact_for_a_held_delayed_command() -> None:
    """Against a fine-grained integral of the same held command, for delays within a period
    and beyond it."""
    command = np.random.default_rng(4).normal(0.0, 0.1, 200)
    fine = 1000
    for delay in (0.0, 0.37e-3, 1e-3, 1.63e-3):
        t = (np.arange(200 * fine) + 0.5) * (PERIOD_S / fine)  # midpoints
        index = np.floor((t - delay) / PERIOD_S).astype(int)
        torque = np.where(index >= 0, command[np.clip(index, 0, 199)], 0.0)
        first = np.cumsum(torque) * (PERIOD_S / fine)
        second = np.concatenate([[0.0], np.cumsum(first) * (PERIOD_S / fine)])[::fine][:200]
        assert torque_double_integral(command, PERIOD_S, delay) == pytest.approx(
            second, abs=1e-9), delay


@settings(deadline=None, max_examples=25)
@given(st.floats(0.004, 0.03), st.floats(0.05, 0.3), st.floats(0.005, 0.05),
       st.floats(0.0, 1.6e-3), st.integers(0, 2**16))
def test_inertia_fit_recovers_a_sliding_axis(inertia: float, coulomb: float, viscous: float,
                                             delay_s: float, seed: int) -> None:
    """Whatever the inertia, friction and torque delay: the inertia within 0.3 % from an
    angle quantised to the reference encoder's count, the friction and the delay with it."""
    rng = np.random.default_rng(seed)
    command = _steps_command(inertia, coulomb, viscous, 0.5, rng)
    angle = _held_torque_axis(command, inertia, coulomb, viscous, delay_s, 0.5)
    counted = np.floor(angle / COUNT_RAD + rng.uniform()) * COUNT_RAD
    window = slice(int(delay_s / PERIOD_S) + 2, len(command))
    fit = inertia_fit(counted, command, PERIOD_S, window)
    assert fit["inertia_kg_m2"] == pytest.approx(inertia, rel=0.003)
    assert fit["friction_nm"] == pytest.approx(coulomb, abs=2e-3)
    assert fit["viscous_nm_s_per_rad"] == pytest.approx(viscous, abs=4e-3)
    assert fit["torque_delay_s"] == pytest.approx(delay_s, abs=3e-5)
    assert fit["residual_rms_rad"] < COUNT_RAD


def _gyro_of(speed_of: Callable[[float], float], seconds: float, bandwidth_hz: float,
             delay: int, noise_rad_s: float, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
    """(encoder angle quantised to the reference count, gyro samples) of a shaft moving at
    ``speed_of(t)`` from rest, the gyro a first-order lag (RK4, 8 steps a period) ``delay``
    samples late, with white noise."""
    n = round(seconds / PERIOD_S)
    sub_steps = 8
    h = PERIOD_S / sub_steps
    tau = 1.0 / (2.0 * math.pi * bandwidth_hz)
    angle, lag, t = 0.0, 0.0, 0.0
    angles, lags = np.empty(n), np.empty(n)
    for k in range(n):
        angles[k], lags[k] = angle, lag
        for _ in range(sub_steps):
            w0, w1, w2 = speed_of(t), speed_of(t + 0.5 * h), speed_of(t + h)
            k1 = (w0 - lag) / tau
            k2 = (w1 - (lag + 0.5 * h * k1)) / tau
            k3 = (w1 - (lag + 0.5 * h * k2)) / tau
            k4 = (w2 - (lag + h * k3)) / tau
            lag += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
            angle += h * (w0 + 4 * w1 + w2) / 6.0
            t += h
    gyro = np.concatenate([np.zeros(delay), lags])[:n] + rng.normal(0.0, noise_rad_s, n)
    counted = np.floor(angles / COUNT_RAD + rng.uniform()) * COUNT_RAD
    return counted, gyro


def _speed_steps(low: float, high: float, offset_s: float) -> Callable[[float], float]:
    """The test's speed profile from rest (ramps of 50 ms between two speeds, holds of 0.1 s),
    its corners ``offset_s`` off the sample instants."""
    corners = np.array([0.0, 0.15, 0.3, 0.35, 0.45, 0.5, 0.6, 0.65, 0.75]) + offset_s
    speeds = np.array([0.0, low, low, high, high, low, low, high, high])
    return lambda t: float(np.interp(t, corners, speeds))


@settings(deadline=None, max_examples=15)
@given(st.floats(30.0, 150.0), st.integers(0, 3), st.floats(0.0, 1e-3),
       st.integers(0, 2**16))
def test_gyro_lag_fit_tells_the_lag_from_the_delay(bandwidth_hz: float, delay: int,
                                                   offset_s: float, seed: int) -> None:
    """A first-order lag of 30 to 150 Hz, 0 to 3 samples late, the reference gyro's noise and
    encoder count, corners anywhere between samples: the delay exactly, the bandwidth within
    2 %, a residual of a few µrad, and every other delay a clearly worse fit."""
    rng = np.random.default_rng(seed)
    angle, gyro = _gyro_of(_speed_steps(0.3, 0.7, offset_s), 0.9, bandwidth_hz, delay,
                           3.5e-5, rng)
    fit = gyro_lag_fit([(angle, gyro)], PERIOD_S)
    assert fit["delay_samples"] == delay
    assert fit["bandwidth_hz"] == pytest.approx(bandwidth_hz, rel=0.02)
    assert fit["residual_rms_rad"] < 3e-6 and not fit["at_limit"]
    assert fit["scale_factor"][0] == pytest.approx(1.0, abs=1e-3)
    others = [row["residual_rms_rad"] for row in fit["by_delay"] if row["delay_samples"] != delay]
    assert min(others) > 2.0 * fit["residual_rms_rad"]


def test_gyro_lag_fit_reports_a_scale_factor_and_bias_and_a_delay_at_its_limit() -> None:
    """A gyro reading 0.5 % high with a bias is fitted as such; a delay beyond what was tried
    is a bound (``at_limit``)."""
    rng = np.random.default_rng(7)
    angle, gyro = _gyro_of(_speed_steps(0.3, 0.7, 0.0004), 0.9, 60.0, 1, 3.5e-5, rng)
    fit = gyro_lag_fit([(angle, 1.005 * gyro + 2e-4)], PERIOD_S)
    assert fit["scale_factor"][0] == pytest.approx(1.005, abs=1e-3)
    assert fit["bias_rad_s"][0] == pytest.approx(2e-4, abs=2e-5)
    assert fit["bandwidth_hz"] == pytest.approx(60.0, rel=0.02) and fit["delay_samples"] == 1
    late = gyro_lag_fit([(angle, gyro)], PERIOD_S, max_delay_samples=0)
    assert late["delay_samples"] == 0 and late["at_limit"]


def test_the_first_order_hold_lag_of_a_ramp_trails_it_by_tau() -> None:
    """An angle growing at 1 rad/s from rest: the lag of it settles tau behind."""
    angle = np.arange(200) * PERIOD_S
    taus = np.array([1e-3, 4e-3])
    lagged = first_order_hold_lag(angle, taus, PERIOD_S)
    assert angle[-1] - lagged[:, -1] == pytest.approx(taus, rel=1e-6)


def _reference_gains(params: ControllerParams) -> ControllerParams:
    """The reference platform's tuned gains (fcpid tune, in-process), without tuning."""
    return replace(params, kp=3.6037, ki=632.23, kd=0.013694, t_f=0.00038)


def _report(inertia: float, bandwidth_hz: float, delay: int) -> dict:
    """An identification's report as the params need it, its figures numpy scalars as fits
    leave them (the TOML must still be TOML)."""
    friction = {"f_max": 0.3, "f_k": 0.1, "omega_s": 0.002, "m_v": 0.02}
    return {"cw": friction, "ccw": friction, "f_yh": 0.99, "lambda_j": 0.05,
            "inertia": {"inertia_kg_m2": np.float64(inertia)},
            "gyro": {"bandwidth_hz": np.float64(bandwidth_hz),
                     "delay_samples": np.int64(delay), "at_limit": False}}


def _identified(inertia: float, bandwidth_hz: float, delay: int) -> Identification:
    """:func:`_report` as the identifier returns it."""
    return Identification.from_report(_report(inertia, bandwidth_hz, delay))


def test_the_params_get_the_measured_observer_figures_and_the_rule_s_process_noise(
        reference_params: ControllerParams) -> None:
    base = _reference_gains(reference_params)
    result = _identified(0.0112, 58.0, 0)
    params = params_from_mapping(parse_toml_text(params_toml(result, base), "identified"))
    o = params.observer
    assert (o.inertia_kg_m2, o.gyro_bandwidth_hz, o.gyro_delay_samples) == (0.0112, 58.0, 0)
    rule = choose_observer_tuning(params, quantized_header(params).scalings)
    design = observer_design(result, base)
    assert o.process_noise == rule.process_noise == design["process_noise"]
    assert o.derivative_scale == rule.derivative_scale == design["derivative_scale"]
    defaults = ObserverParams()
    for key in ("actuation_delay_s", "motor_bandwidth_hz", "gyro_noise_rad_s", "bound_margin",
                "model"):
        assert getattr(o, key) == getattr(defaults, key), key
    # a report without the axis test (an older one) leaves the base's observer as it is
    older = Identification.from_report({k: v for k, v in result.report.items()
                                        if k not in ("inertia", "gyro")})
    kept = params_from_mapping(parse_toml_text(params_toml(older, base), "identified"))
    assert kept.observer == base.observer


def test_a_gyro_delay_beyond_the_observer_s_is_folded_into_its_lag(
        reference_params: ControllerParams) -> None:
    """Three samples late at 100 Hz: the observer gets two, and a lag one period longer."""
    design = observer_design(_identified(0.011, 100.0, 3), _reference_gains(reference_params))
    assert design["gyro_delay_samples"] == 2
    tau = 1.0 / (2.0 * math.pi * 100.0) + PERIOD_S
    assert design["gyro_bandwidth_hz"] == pytest.approx(1.0 / (2.0 * math.pi * tau))
    assert any("beyond the 2 the observer models" in w for w in design["warnings"])


def test_a_rule_that_finds_no_process_noise_keeps_the_base_s(
        reference_params: ControllerParams) -> None:
    """A loop the PID alone cannot close: no process noise keeps it stable, so the base's
    stays, and the report says why."""
    wild = replace(reference_params, kp=40.0)
    design = observer_design(_identified(0.011, 59.5, 0), wild)
    assert design["process_noise"] == wild.observer.process_noise
    assert design["process_noise_rule"].startswith("kept: no observer process noise")
    assert design["derivative_scale"] == wild.observer.derivative_scale
    assert any("process_noise" in w for w in design["warnings"])


def test_a_rule_that_relaxes_the_inertia_error_says_so(reference_params: ControllerParams
                                                       ) -> None:
    design = observer_design(_identified(0.011, 59.5, 1), _reference_gains(reference_params))
    assert design["process_noise_rule"] == "host.observer_design.choose_observer_tuning"
    assert any("not 30 %" in w for w in design["warnings"])


def test_axis_errors_against_the_truth() -> None:
    truth = {"inertia_kg_m2": 0.011, "gyro_bandwidth_hz": 59.5, "gyro_delay_samples": 1}
    report = {**_report(0.0111, 60.0, 1), "truth": {"axis": truth}}
    errors = axis_errors(Identification.from_report(report))
    assert errors["inertia_percent"] == pytest.approx(100.0 * (0.0111 / 0.011 - 1.0))
    assert errors["gyro_bandwidth_percent"] == pytest.approx(100.0 * (60.0 / 59.5 - 1.0))
    assert errors["gyro_delay_samples"] == 0
    assert axis_errors(_identified(0.0111, 60.0, 1)) is None
    unmeasured = Identification.from_report({**report, "inertia": {"error": "x"}})
    assert axis_errors(unmeasured)["inertia_percent"] is None


class _PerfectSpeedLoop:
    """A speed loop that holds every reference exactly on a rigid axis (J 0.011 kg·m², f_k
    0.1 N·m, m_v 0.02): the encoder integrates the reference, the torque is what the axis
    needs (no delay), the gyro reads the speed at once. ``stall`` makes the cw runs stop
    halfway (as a loop that rings would)."""

    def __init__(self, scalings, stall: bool = False) -> None:
        self.scalings = scalings
        self.stall = stall
        self.sim_ticks = 0
        self.segments: list = []

    def run(self, segments: list) -> RunTrace:
        self.segments.append(segments)
        speed = np.concatenate([
            np.linspace(self.scalings.speed_from_q31(s.start),
                        self.scalings.speed_from_q31(s.start if s.end is None else s.end),
                        s.duration_ticks, endpoint=False) for s in segments])
        if self.stall and speed[len(speed) // 2] > 0:
            speed[len(speed) // 2:len(speed) // 2 + 20] = 0.0
        accel = np.gradient(speed, self.scalings.period_s)
        torque = 0.011 * accel + 0.1 * np.sign(speed) + 0.02 * speed
        counts = np.floor(np.concatenate([[0.0], np.cumsum(speed[:-1])]) * (
            self.scalings.period_s / COUNT_RAD)).astype(np.int64)
        return RunTrace(speed, speed, torque, np.zeros_like(speed), self.scalings.period_s,
                        encoder_counts=counts)


def test_the_speed_steps_stay_within_the_options_limits(pid_image) -> None:
    scalings = pid_image.header.scalings
    loop = _PerfectSpeedLoop(scalings)
    ident = Identifier(loop, scalings, COUNT_RAD, IdentifyOptions())
    assert ident.axis_plan() == (0.3, 0.7, 3)
    motion = ident.axis_motion(-1)
    angle = motion["angle_rad"]
    assert -np.min(angle) < IdentifyOptions().max_travel_rad
    assert np.max(np.abs(motion["trace"].reference_rad_s)) == pytest.approx(0.7, rel=1e-3)
    slow = Identifier(loop, scalings, COUNT_RAD, IdentifyOptions(max_speed_rad_s=0.35))
    assert slow.axis_plan() == pytest.approx((0.15, 0.35, 3))
    # 0.12 rad at the low speed, 0.15 rad per step up and down
    short = Identifier(loop, scalings, COUNT_RAD, IdentifyOptions(max_travel_rad=0.35))
    assert short.axis_plan()[2] == 1
    with pytest.raises(DriveError, match=re.escape("--max-travel 0.2 rad is too short")):
        Identifier(loop, scalings, COUNT_RAD, IdentifyOptions(max_travel_rad=0.2)).axis_plan()
    with pytest.raises(DriveError, match=re.escape("--max-speed 0.09 rad/s leaves no")):
        Identifier(loop, scalings, COUNT_RAD, IdentifyOptions(max_speed_rad_s=0.09)).axis_plan()


def test_a_run_that_stopped_is_left_out_of_the_inertia(pid_image) -> None:
    """The cw run stalls: the inertia comes from the ccw run alone, and says so; with every
    run stalled there is no inertia (AxisTestError), but the gyro's lag is still fitted."""
    scalings = pid_image.header.scalings
    ident = Identifier(_PerfectSpeedLoop(scalings, stall=True), scalings, COUNT_RAD,
                       IdentifyOptions())
    result = ident.axis()
    inertia = result["inertia"]
    assert set(inertia["left_out"]) == {"cw"} and "cw" not in inertia
    assert "the shaft slowed to" in inertia["left_out"]["cw"]
    assert inertia["inertia_kg_m2"] == pytest.approx(0.011, rel=0.01)
    assert result["gyro"]["at_limit"]  # a gyro without lag: the grid's fastest
    with pytest.raises(AxisTestError, match="did not slide steadily: cw: the shaft slowed"):
        ident.inertia({"cw": result["motions"]["cw"]})


AXIS_PLATFORMS = {
    "light_axis": "# Half the reference's inertia, a 40 Hz gyro one sample late\n"
                  "[axis]\nload_inertia_kg_m2 = 0.0045\nmotor_inertia_kg_m2 = 0.001\n\n"
                  "[gyro]\nbandwidth_hz = 40.0\ndelay_samples = 1\n",
    "heavy_axis": "# Twice the reference's inertia, a 100 Hz gyro two samples late\n"
                  "[axis]\nload_inertia_kg_m2 = 0.018\nmotor_inertia_kg_m2 = 0.004\n\n"
                  "[gyro]\nbandwidth_hz = 100.0\ndelay_samples = 2\n",
}
"""The platform files of docs/identification.md's inertia and gyro-lag table."""


@pytest.mark.parametrize("name", list(AXIS_PLATFORMS))
def test_inertia_and_gyro_lag_on_the_embedded_emulator(
        name: str, tmp_path: Path, reference_params: ControllerParams) -> None:
    """Platform files with half and twice the reference's inertia, a 40 Hz gyro one sample
    late and a 100 Hz one two samples late, each with its speed loop tuned, on a still base
    as fcpid identify runs them: the inertia within 5 %, the bandwidth within 10 %, the delay
    exact, both directions used."""
    path = tmp_path / f"{name}_platform.toml"
    path.write_text(AXIS_PLATFORMS[name])
    platform = load_platform(path).with_base("none")
    truth = axis_truth(platform)
    tuned = ziegler_nichols(reference_params, platform).params
    image = build_controller_image(tuned.with_features(FeatureFlag.pid_baseline()))
    with EmbeddedEmulator(platform, {1: image}) as emu, emu.client(1) as client:
        ident = Identifier.on_drive(client, IdentifyOptions(), rig=Rig(seed=1))
        client.enable()
        result = ident.axis()
    inertia, gyro = result["inertia"], result["gyro"]
    assert not inertia["left_out"]
    assert inertia["inertia_kg_m2"] == pytest.approx(truth["inertia_kg_m2"], rel=0.05)
    assert gyro["bandwidth_hz"] == pytest.approx(truth["gyro_bandwidth_hz"], rel=0.10)
    assert gyro["delay_samples"] == truth["gyro_delay_samples"]
    # the torque's delay: the bus's 0.425 ms and the 800 Hz current loop's 0.2 ms
    for direction in ("cw", "ccw"):
        assert 0.5e-3 < inertia[direction]["torque_delay_s"] < 0.75e-3, direction
