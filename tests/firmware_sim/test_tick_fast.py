"""The hand-inlined tick (the ``python`` engine) against the reference tick, tick by tick on
random images and inputs (every feature flag, extremes, every saturation); the conformance
vectors pin both (tests/firmware_sim/test_vectors.py)."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.controller import FcpidController
from firmware_sim.engines import new_controller
from firmware_sim.tick_fast import FastFcpidController
from protocol.image import ControllerImage, FeatureFlag
from tests.firmware.randomized import extreme_presliding_image, random_image, random_inputs


def _same_run(image: ControllerImage, inputs: list[tuple[int, int, int, int, int]]) -> None:
    reference, fast = FcpidController(image), FastFcpidController(image)
    for n, args in enumerate(inputs):
        assert fast.tick(*args) == reference.tick(*args), (n, args)
        assert fast.telemetry() == reference.telemetry(), (n, args)
        assert fast.state() == reference.state() and fast.theta == reference.theta, (n, args)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**64))
def test_random_images_and_inputs_tick_alike(seed: int, fcpid_image: ControllerImage) -> None:
    rng = random.Random(seed)  # one draw: the image and the ticks come from it
    image = random_image(rng, fcpid_image)
    _same_run(image, random_inputs(rng, image, 150))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**64), flags=st.sampled_from([
    FeatureFlag.fcpid(), FeatureFlag.fcpid_presliding(), FeatureFlag.fcpid_observer(),
    FeatureFlag.every()]))
def test_every_preset_ticks_alike_with_random_coefficients(seed: int, flags: FeatureFlag,
                                                           fcpid_image: ControllerImage) -> None:
    rng = random.Random(seed)
    image = random_image(rng, fcpid_image, flags_set=int(flags))
    _same_run(image, random_inputs(rng, image, 200))


def test_the_extreme_presliding_image_ticks_alike(fcpid_image: ControllerImage) -> None:
    rng = random.Random(7)
    image = extreme_presliding_image(fcpid_image, int(FeatureFlag.fcpid_presliding()))
    _same_run(image, random_inputs(rng, image, 2000))


def test_the_python_engine_runs_the_fast_tick(fcpid_image: ControllerImage) -> None:
    assert type(new_controller(fcpid_image, "python")) is FastFcpidController
