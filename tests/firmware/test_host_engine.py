"""The C port built for this machine: bit-exact with the Python image, a drop-in engine."""

from __future__ import annotations

import ctypes
import random
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware.host import HostController, input_dtype, library, run_ticks
from firmware_sim.controller import FcpidController
from firmware_sim.vectors import COLUMNS, read_vector
from protocol.image import ControllerImage, parse_image
from tests.firmware.imagefuzz import mutate, python_class
from tests.firmware.randomized import random_image, random_inputs
from tools.gen_vectors import DEFAULT_OUT

VECTOR_FILES = sorted(DEFAULT_OUT.glob("*.csv"))
FIELDS = FcpidController.TELEMETRY_FIELDS + tuple(
    f for f in FcpidController.STATE_FIELDS if f not in FcpidController.TELEMETRY_FIELDS)


def _image_of(path: Path) -> ControllerImage:
    return parse_image((path.parent / read_vector(path).image_name).read_bytes())


def _row(ctl: object, inputs: tuple[int, ...]) -> tuple[int, ...]:
    return (*inputs, *(int(getattr(ctl, c.removeprefix("state_"))) for c in COLUMNS[5:]))


def _mismatch(path: Path, expected: tuple[int, ...], got: tuple[int, ...]) -> str:
    return f"{path.name} tick {expected[0]}: " + ", ".join(
        f"{c}: {e} != {g}" for c, e, g in zip(COLUMNS, expected, got, strict=True) if e != g)


@pytest.mark.parametrize("path", VECTOR_FILES, ids=lambda p: p.stem)
def test_every_vector_is_bit_exact_tick_by_tick(path: Path) -> None:
    vec = read_vector(path)
    ctl = HostController(_image_of(path))
    for row in vec.rows:
        ctl.tick(row[1], row[2], row[3], row[4])
        got = _row(ctl, row[:5])
        assert got == row, _mismatch(path, row, got)


@pytest.mark.parametrize("path", VECTOR_FILES[::4], ids=lambda p: p.stem)
def test_vectors_are_bit_exact_many_ticks_per_call(path: Path) -> None:
    vec = read_vector(path)
    inputs = np.zeros(len(vec.rows), dtype=input_dtype())
    for j, name in enumerate(("gyro_q31", "mode", "ref", "pos_ref"), start=1):
        inputs[name] = [r[j] for r in vec.rows]
    chunks = [c.copy() for c in run_ticks(HostController(_image_of(path)), inputs, chunk=97)]
    after = np.concatenate(chunks)
    for n, row in enumerate(vec.rows):
        got = (*row[:5], *(int(after[c.removeprefix("state_")][n]) for c in COLUMNS[5:]))
        assert got == row, _mismatch(path, row, got)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**64))
def test_random_images_and_inputs_agree_with_python(seed: int,
                                                    fcpid_image: ControllerImage) -> None:
    rng = random.Random(seed)  # one draw: the image and 120 ticks come from it
    image = random_image(rng, fcpid_image)
    py, c = FcpidController(image), HostController(image)
    for n, args in enumerate(random_inputs(rng, image, 120)):
        assert c.tick(*args) == py.tick(*args)
        assert c.telemetry() == py.telemetry() and c.state() == py.state(), (n, args)


def test_drop_in_interface_reset_theta_and_feedforward(fcpid_image: ControllerImage) -> None:
    py, c = FcpidController(fcpid_image), HostController(fcpid_image)
    ref = fcpid_image.header.scalings.speed_to_q31(0.01)
    for ctl in (py, c):
        for _ in range(30):
            ctl.tick(ref // 2, 1, ref)
        ctl.theta = 123_456_789  # the node keeps the angle across an image reload
        ctl.reset()
    assert c.state() == py.state() and c.theta == 123_456_789
    assert c.image is fcpid_image and c.TELEMETRY_FIELDS == py.TELEMETRY_FIELDS
    for sign in (1, -1):
        for speed in (0, ref, -ref, 2**31 - 1, -(2**31)):
            for ticks in (None, 0, 3, 50):
                args = (sign, speed, ticks, 20 << 16)
                assert c.feedforward_q15(*args) == py.feedforward_q15(*args), args


def test_inputs_outside_the_c_types_are_refused_not_wrapped(fcpid_image: ControllerImage) -> None:
    ctl = HostController(fcpid_image)
    with pytest.raises(ValueError, match="outside its C type"):
        ctl.tick(2**31, 1, 0)
    with pytest.raises(ValueError, match="outside its C type"):
        ctl.tick(0, 2, 0, 2**63)
    assert ctl.theta == 0  # nothing ran


def test_crc32_is_zlibs() -> None:
    lib = library()
    rng = random.Random(3)
    for n in (0, 1, 2, 31, 1000):
        data = rng.randbytes(n)
        assert lib.fcpid_crc32(data, n) == zlib.crc32(data)


def _c_class(data: bytes) -> str:
    lib = library()
    buf = ctypes.create_string_buffer(4096)
    status = lib.fcpid_image_parse(data, len(data), buf)
    return lib.fcpid_image_status_name(status).decode()


@pytest.mark.parametrize("name", ["fcpid", "pid", "tight"])
def test_vector_images_parse_in_c(name: str) -> None:
    assert _c_class((DEFAULT_OUT / f"{name}.fcpimg").read_bytes()) == "ok"


@settings(max_examples=400, deadline=None)
@given(seed=st.integers(0, 2**64), name=st.sampled_from(["fcpid", "pid", "tight"]))
def test_damaged_images_get_the_python_refusal_class(seed: int, name: str) -> None:
    data = mutate((DEFAULT_OUT / f"{name}.fcpimg").read_bytes(), random.Random(seed))
    assert _c_class(data) == python_class(data)
