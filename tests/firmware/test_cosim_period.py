"""The co-simulation's period in C (``fcpid_cosim_run``, the c engine's run_sequence): the
same trace and the same states afterwards as the Python loop, bit for bit, on every platform
file, each preset, with and without base motion and the oracle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware.plant import PERIODS_PER_CALL
from firmware_sim.cosim import CoSimulation
from firmware_sim.drive.sequencer import Sequencer, Step
from firmware_sim.platform.config import PlatformConfig, load_platform, reference_platform
from host.image_builder import build_controller_image
from host.params import REFERENCE_PARAMS, load_params
from protocol.image import FEATURE_PRESETS, ControllerImage
from protocol.modes import ControlMode

DATA = Path(__file__).resolve().parents[1] / "data"
PLATFORM_FILES = ("reference", *sorted(p.name for p in DATA.glob("*_platform.toml")))


def _platform(name: str) -> PlatformConfig:
    return reference_platform() if name == "reference" else load_platform(DATA / name)


def _steps(image: ControllerImage, periods: int = 6) -> tuple[Step, ...]:
    """Exp. 1's square wave, a torque ramp that stops on motion (the breakaway test), and a
    position segment whose target moves."""
    s = image.header.scalings
    a = s.speed_to_q31(0.0035)
    speed, torque, position = (int(m) for m in (ControlMode.SPEED, ControlMode.TORQUE,
                                                ControlMode.POSITION))
    square = tuple(Step(speed, 180, sign * a, sign * a) for _ in range(periods)
                   for sign in (1, -1))
    return (*square, Step(torque, 600, 0, 12_000, stop_on_motion=True),
            Step(position, 400, a, -a), Step(speed, 50, 0, 0))


def _run(image: ControllerImage, cfg: PlatformConfig, engine: str, oracle: bool,
         steps: tuple[Step, ...], extra_ticks: int = 40) -> tuple[object, ...]:
    sim = CoSimulation(image, cfg, oracle=oracle, engine=engine)
    seq = Sequencer()
    seq.start(steps, 0, 0)
    trace = sim.run_sequence(seq, image.header.scalings.speed_to_q31(5e-4),
                             sum(st.duration_ticks for st in steps) + extra_ticks)
    plant, estimator = sim.plant, sim.base_rate
    return (trace, (seq.index, seq.k, seq.ticks_run, seq.pos_ref, seq.state), sim.gyro_q31,
            sim.tick_count, plant.rng.getstate(), list(plant.gyro_fifo), plant._period_mark,
            plant.period_friction_nm, (estimator.last_count, estimator.filtered_q31),
            sim.controller.state(), sim.controller.telemetry())


def _assert_same(python: tuple[object, ...], c: tuple[object, ...]) -> None:
    trace_p, trace_c = python[0], c[0]
    assert len(trace_p) == len(trace_c) > 0
    for name, values in trace_p.columns.items():
        # the bit patterns: a -0.0 against 0.0 or a NaN would show
        assert np.array_equal(values.view(np.int64), trace_c.columns[name].view(np.int64)), name
    assert python[1:] == c[1:]


@pytest.mark.parametrize("preset", ["pid", "fcpid", "fcpid-presliding", "fcpid-observer"])
@pytest.mark.parametrize("name", PLATFORM_FILES)
def test_the_c_period_is_the_python_loop_bit_for_bit(name: str, preset: str) -> None:
    image = build_controller_image(load_params(REFERENCE_PARAMS).with_features(
        FEATURE_PRESETS[preset]))
    oracle = preset == "fcpid"
    for cfg in (_platform(name), _platform(name).with_base("none")):
        steps = _steps(image)
        _assert_same(_run(image, cfg, "python", oracle, steps),
                     _run(image, cfg, "c", oracle, steps))


def test_a_run_longer_than_one_call_and_one_that_stops_on_motion_last() -> None:
    """Several calls of PERIODS_PER_CALL periods carry the state on; a sequence whose last
    segment ends on motion disables the drive on that tick and stops the run."""
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    periods = PERIODS_PER_CALL // 360 + 2
    steps = (*_steps(image, periods)[:2 * periods],
             Step(int(ControlMode.TORQUE), 2_000, 0, 20_000, stop_on_motion=True))
    python = _run(image, reference_platform(), "python", False, steps)
    c = _run(image, reference_platform(), "c", False, steps)
    _assert_same(python, c)
    assert len(python[0]) > PERIODS_PER_CALL
    assert python[1][2] < sum(st.duration_ticks for st in steps)  # it stopped on motion


def _prepared(engine: str, steps: tuple[Step, ...]) -> tuple[CoSimulation, Sequencer]:
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    sim = CoSimulation(image, reference_platform(), engine=engine)
    seq = Sequencer()
    seq.start(steps, 0, 0)
    return sim, seq


@pytest.mark.parametrize("steps, error", [
    ((Step(int(ControlMode.SPEED), 2, 0, 0), Step(int(ControlMode.SPEED), 0, 0, 0)),
     ZeroDivisionError),
    ((), IndexError),
])
def test_a_sequence_the_c_period_does_not_take_fails_as_the_python_loop_does(
        steps: tuple[Step, ...], error: type[Exception]) -> None:
    """A step of no ticks, an empty sequence: the drive refuses them; in process the c
    engine leaves them to the Python loop, which raises, never the C code (a division by
    zero there would kill the process)."""
    for engine in ("python", "c"):
        sim, seq = _prepared(engine, steps)
        with pytest.raises(error):
            sim.run_sequence(seq, 0, 5)


@pytest.mark.parametrize("field, error", [("gyro_state", OverflowError),
                                          ("theta_m", ValueError)])
def test_a_diverged_plant_raises_what_the_python_loop_raises(field: str,
                                                             error: type[Exception]) -> None:
    """An infinite gyro reading (its quantum) and a NaN shaft angle (the encoder): the same
    exception on both engines, as a campaign records it by its type."""
    value = float("inf") if field == "gyro_state" else float("nan")
    raised = []
    for engine in ("python", "c"):
        sim, seq = _prepared(engine, (Step(int(ControlMode.SPEED), 50, 0, 0),))
        sim.run_sequence(seq, 0, 10)
        setattr(sim.plant, field, value)
        with pytest.raises(error) as caught:
            sim.run_sequence(seq, 0, 10)
        raised.append((type(caught.value), str(caught.value)))
    assert raised[0] == raised[1]


def test_no_ticks_leave_every_state_as_it_was() -> None:
    results = []
    for engine in ("python", "c"):
        sim, seq = _prepared(engine, (Step(int(ControlMode.SPEED), 100, 1 << 20, 1 << 20),))
        sim.run_sequence(seq, 0, 50)
        before = (sim.gyro_q31, sim.tick_count, seq.ticks_run)
        assert len(sim.run_sequence(seq, 0, 0)) == 0
        results.append(before)
        assert (sim.gyro_q31, sim.tick_count, seq.ticks_run) == before
    assert results[0] == results[1]
