"""firmware/plant.py: the emulated axis integrated in C gives the Python plant's results bit
for bit, on every platform file, each base motion, and randomised torque sequences."""

from __future__ import annotations

import math
import random
import struct
from dataclasses import replace
from pathlib import Path

import pytest

from firmware.plant import MAX_SUB_STEPS_PER_CALL, STATE_FIELDS, CAxisPlant
from firmware_sim.cosim import CoSimulation, constant_reference
from firmware_sim.engines import new_plant
from firmware_sim.platform.config import PlatformConfig, load_platform, reference_platform
from firmware_sim.platform.plant import AxisPlant
from host.image_builder import build_controller_image
from host.params import REFERENCE_PARAMS, load_params
from protocol.modes import ControlMode

DATA = Path(__file__).resolve().parents[1] / "data"
PLATFORM_FILES = ("reference", *sorted(p.name for p in DATA.glob("*_platform.toml")))
PERIOD_S = 1e-3


def _platform(name: str) -> PlatformConfig:
    return reference_platform() if name == "reference" else load_platform(DATA / name)


def _file_base(cfg: PlatformConfig) -> PlatformConfig:
    """A recorded base motion: a 2 Hz sway of 0.5° sampled every 7 ms, 3 s long."""
    samples = tuple((k * 0.007, math.radians(0.5) * math.sin(2 * math.pi * 2.0 * k * 0.007))
                    for k in range(430))
    return cfg.with_base("file", samples=samples)


def _bits(value: float) -> bytes:
    """The double's bytes: equal values with different signs of zero, or NaNs, differ."""
    return struct.pack("<d", value)


def _compare(cfg: PlatformConfig, ticks: int, seed: int) -> None:
    """Both plants through ``ticks`` periods of a random torque programme (a new command
    every few periods, up to the motor's peak and beyond, applied after a random actuation
    delay), with the oracle on a third of the way: every state, gyro sample and encoder
    reading equal, tick by tick."""
    python, c = AxisPlant(cfg, PERIOD_S), CAxisPlant(cfg, PERIOD_S)
    rng = random.Random(seed)
    peak = cfg.motor.peak_torque_nm
    command = 0.0
    for tick in range(ticks):
        if tick % rng.choice((1, 7, 50)) == 0:
            command = rng.uniform(-1.2, 1.2) * peak * rng.random() ** 2
        if tick == ticks // 3:
            python.oracle = c.oracle = True
        assert _bits(python.sample_gyro()) == _bits(c.sample_gyro()), tick
        python.end_period()
        c.end_period()
        assert python.encoder_counts() == c.encoder_counts(), tick
        delay = rng.choice((0.0, 1.7e-4, 4e-4, PERIOD_S * rng.random()))
        for plant in (python, c):
            plant.advance(delay)
            plant.set_torque_command(command)
            plant.advance(PERIOD_S - delay)
        differ = [k for k in STATE_FIELDS if _bits(getattr(python, k)) != _bits(getattr(c, k))]
        assert not differ, (tick, {k: (getattr(python, k), getattr(c, k)) for k in differ})
    assert _bits(python.relative_speed) == _bits(c.relative_speed)
    assert _bits(python.period_friction_nm) == _bits(c.period_friction_nm)


@pytest.mark.parametrize("base", ["none", "sine", "file"])
@pytest.mark.parametrize("name", PLATFORM_FILES)
def test_the_c_plant_is_the_python_plant_bit_for_bit(name: str, base: str) -> None:
    cfg = _platform(name)
    cfg = _file_base(cfg) if base == "file" else cfg.with_base(base)
    _compare(cfg, 6_000, seed=len(name))


def test_a_long_random_torque_sequence_stays_bit_exact() -> None:
    """10⁵ periods on the reference platform with its base motion, the structural mode, the
    memory and a torque ripple of 37 cycles a revolution: nothing drifts apart."""
    cfg = reference_platform()
    cfg = replace(cfg, axis=replace(cfg.axis, resonance_hz=180.0, resonance_damping=0.05),
                  memory=replace(cfg.memory, slip_distance_cw_rad=0.002,
                                 slip_distance_ccw_rad=0.0005),
                  friction=replace(cfg.friction, ripple_fraction=0.05,
                                   ripple_cycles_per_rev=37))
    _compare(cfg, 100_000, seed=11)


def _variant(name: str) -> PlatformConfig:
    """Branches no platform file takes: LuGre (no elastic range), memory one way only, no
    Coulomb friction (the level reaches zero when sliding fast: no bristle), a ripple on a
    recorded base."""
    cfg = reference_platform()
    f = cfg.friction
    if name == "lugre":
        return replace(cfg, presliding=replace(cfg.presliding, elastic_fraction=0.0))
    if name == "memory_cw_only":
        return replace(cfg, memory=replace(cfg.memory, slip_distance_cw_rad=0.003,
                                           slip_distance_ccw_rad=0.0))
    if name == "no_coulomb":
        return replace(cfg, friction=replace(f, cw=replace(f.cw, f_k=0.0),
                                             ccw=replace(f.ccw, f_k=0.0)))
    return _file_base(replace(cfg, friction=replace(f, ripple_fraction=0.1,
                                                    ripple_cycles_per_rev=100)))


@pytest.mark.parametrize("name", ["lugre", "memory_cw_only", "no_coulomb", "ripple_on_file"])
def test_the_branches_no_platform_file_takes_are_bit_exact_too(name: str) -> None:
    _compare(_variant(name), 6_000, seed=3)


def test_an_advance_beyond_an_int32_of_sub_steps_runs_in_several_calls() -> None:
    """The C call's sub-step count is an int32: a longer advance runs as several calls, each
    carrying the state on, so it integrates the whole duration."""
    calls: list[int] = []
    plant = CAxisPlant(reference_platform().with_base("none"), PERIOD_S)
    real = plant._advance

    def counting(address: int, n: int, *factors: float) -> None:
        calls.append(n)
        real(address, min(n, 3), *factors)  # the counts are what is checked, not 2**31 steps

    plant._advance = counting
    plant._coefficients = lambda duration: ((1 << 32) + 5, 1e-4, 0.1, 0.1)  # type: ignore
    plant.advance(1.0)
    assert calls == [MAX_SUB_STEPS_PER_CALL, MAX_SUB_STEPS_PER_CALL, 7]


def test_the_c_engine_picks_the_c_plant_and_the_co_simulation_agrees() -> None:
    """The co-simulation on the c engine (C tick, C plant) runs the Python engine's closed
    loop exactly: the same trace, column by column."""
    assert isinstance(new_plant(reference_platform(), PERIOD_S, "c"), CAxisPlant)
    assert type(new_plant(reference_platform(), PERIOD_S, "python")) is AxisPlant
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    reference = constant_reference(ControlMode.SPEED,
                                   image.header.scalings.speed_to_q31(0.01))
    traces = {engine: CoSimulation(image, reference_platform(), engine=engine).run(
        3_000, reference) for engine in ("python", "c")}
    for column, values in traces["python"].columns.items():
        assert (values == traces["c"].columns[column]).all(), column
