"""The C port built for this machine: bit-exact with the Python image, a drop-in engine."""

from __future__ import annotations

import random
import struct
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware.host import HostController, input_dtype, library, parse_in_c, run_ticks
from firmware_sim.controller import FcpidController
from firmware_sim.flash import SLOT_BASE, SLOT_SIZE, Flash, slot_bytes
from firmware_sim.friction_q15 import presliding_step_q31
from firmware_sim.vectors import COLUMNS, INPUT_COLUMNS, read_vector
from protocol.image import (
    TRAILER_MAGIC,
    ControllerImage,
    ImageError,
    image_crc32,
    image_trailer,
    parse_image,
)
from protocol.scaling import INT32_MAX, INT32_MIN
from tests import keys
from tests.firmware.imagefuzz import mutate, observer_field, python_class
from tests.firmware.randomized import random_image, random_inputs
from tools.gen_vectors import DEFAULT_OUT

VECTOR_FILES = sorted(DEFAULT_OUT.glob("*.csv"))
N_IN = len(INPUT_COLUMNS)
"""tick and the tick's arguments: the first columns of a vector row."""
FIELDS = FcpidController.TELEMETRY_FIELDS + tuple(
    f for f in FcpidController.STATE_FIELDS if f not in FcpidController.TELEMETRY_FIELDS)


def _image_of(path: Path) -> ControllerImage:
    return parse_image((path.parent / read_vector(path).image_name).read_bytes())


def _row(ctl: object, inputs: tuple[int, ...]) -> tuple[int, ...]:
    return (*inputs, *(int(getattr(ctl, c.removeprefix("state_"))) for c in COLUMNS[N_IN:]))


def _mismatch(path: Path, expected: tuple[int, ...], got: tuple[int, ...]) -> str:
    return f"{path.name} tick {expected[0]}: " + ", ".join(
        f"{c}: {e} != {g}" for c, e, g in zip(COLUMNS, expected, got, strict=True) if e != g)


@pytest.mark.parametrize("path", VECTOR_FILES, ids=lambda p: p.stem)
def test_every_vector_is_bit_exact_tick_by_tick(path: Path) -> None:
    vec = read_vector(path)
    ctl = HostController(_image_of(path))
    for row in vec.rows:
        ctl.tick(*row[1:N_IN])
        got = _row(ctl, row[:N_IN])
        assert got == row, _mismatch(path, row, got)


@pytest.mark.parametrize("path", VECTOR_FILES[::4], ids=lambda p: p.stem)
def test_vectors_are_bit_exact_many_ticks_per_call(path: Path) -> None:
    vec = read_vector(path)
    inputs = np.zeros(len(vec.rows), dtype=input_dtype())
    for j, name in enumerate(INPUT_COLUMNS[1:], start=1):
        inputs[name] = [r[j] for r in vec.rows]
    chunks = [c.copy() for c in run_ticks(HostController(_image_of(path)), inputs, chunk=97)]
    after = np.concatenate(chunks)
    for n, row in enumerate(vec.rows):
        got = (*row[:N_IN], *(int(after[c.removeprefix("state_")][n]) for c in COLUMNS[N_IN:]))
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


def test_crc32_and_the_image_crc_are_pythons() -> None:
    lib = library()
    rng = random.Random(3)
    for n in (0, 1, 2, 31, 32, 33, 35, 36, 37, 40, 1000):
        data = rng.randbytes(n)
        assert lib.fcpid_crc32(data, n) == zlib.crc32(data)
        start = rng.getrandbits(32)
        assert lib.fcpid_crc32_continue(start, data, n) == zlib.crc32(data, start)
        assert lib.fcpid_image_crc32(data, n) == image_crc32(data), n


IMAGE_FILES = sorted(DEFAULT_OUT.glob("*.fcpimg"))
IMAGE_NAMES = [p.stem for p in IMAGE_FILES]


def _image_bytes(name: str, signed: bool) -> bytes:
    data = (DEFAULT_OUT / f"{name}.fcpimg").read_bytes()
    return keys.signed(data) if signed else data


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("name", IMAGE_NAMES)
def test_vector_images_parse_in_c_and_the_trailer_is_found(name: str, signed: bool) -> None:
    data = _image_bytes(name, signed)
    image = parse_image(data)
    code, fields = parse_in_c(data)
    assert code == "ok"
    length = len(image.to_bytes())
    assert fields["image_length"] == length and fields["crc32"] == image.crc32
    assert fields["flags"] == image.coefficients.flags
    assert fields["security_counter"] == image.header.security_counter
    shape_at = fields["presliding_shape"]
    assert struct.unpack_from(f"<{len(image.presliding_shape)}h", data, shape_at) == \
        image.presliding_shape
    trailer = image_trailer(data)
    if trailer is None:
        assert (fields["trailer_size"], fields["key_hash"], fields["signature"]) == (0, -1, -1)
    else:  # where the bootloader finds what it verifies
        assert fields["trailer_size"] == trailer.size == len(data) - length
        assert data[fields["key_hash"]:fields["key_hash"] + 32] == trailer.key_hash
        assert data[fields["signature"]:fields["signature"] + 64] == trailer.signature


def test_the_security_counter_is_decoded(fcpid_image: ControllerImage) -> None:
    image = replace(fcpid_image, header=replace(fcpid_image.header, security_counter=54321),
                    _encoded=b"")
    assert parse_in_c(image.to_bytes())[1]["security_counter"] == 54321


def _slot_length_in_python(slot: bytes) -> int:
    flash = Flash()
    flash.data[SLOT_BASE[0]:SLOT_BASE[0] + SLOT_SIZE] = slot
    return len(slot_bytes(flash, 0))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**64), name=st.sampled_from(IMAGE_NAMES), signed=st.booleans())
def test_the_end_of_an_image_in_its_slot_is_found_as_the_drive_does(seed: int, name: str,
                                                                     signed: bool) -> None:
    """fcpid_image_slot_length against firmware_sim/flash.py's slot_bytes: erased flash or
    junk after the image, damaged length fields, trailer totals that do and do not fit."""
    rng = random.Random(seed)
    data = bytearray(_image_bytes(name, signed))
    if rng.random() < 0.3:
        struct.pack_into("<I", data, 12, rng.choice((0, 1, SLOT_SIZE, SLOT_SIZE + 1, 2**32 - 1,
                                                     rng.getrandbits(32))))
    length = struct.unpack_from("<I", data, 12)[0]
    if rng.random() < 0.3 and 0 < length <= SLOT_SIZE - 4:
        data[length:length + 4] = struct.pack("<HH", TRAILER_MAGIC, rng.choice(
            (0, 4, SLOT_SIZE - length, SLOT_SIZE - length + 1, rng.getrandbits(16))))
    damaged = data != _image_bytes(name, signed)
    filler = b"\xff" if rng.random() < 0.5 else rng.randbytes(1)
    slot = bytes(data[:SLOT_SIZE]) + filler * (SLOT_SIZE - min(len(data), SLOT_SIZE))
    found = library().fcpid_image_slot_length(slot, SLOT_SIZE)
    assert found == _slot_length_in_python(slot)
    assert damaged or found == len(data)
    assert library().fcpid_image_slot_length(slot, 15) == 15  # no length field to read


INT32 = st.integers(INT32_MIN, INT32_MAX)


@settings(max_examples=300, deadline=None)
@given(state=INT32, dx=INT32, bound=st.integers(1, INT32_MAX), k=st.integers(0, INT32_MAX),
       shape=st.lists(st.integers(0, 32767), min_size=2, max_size=40))
def test_presliding_step_is_pythons_over_its_whole_domain(state: int, dx: int, bound: int,
                                                          k: int, shape: list[int]) -> None:
    packed = struct.pack(f"<{len(shape)}h", *shape)
    got = library().fcpid_presliding_step_q31(state, dx, bound, k, packed, len(shape))
    assert got == presliding_step_q31(state, dx, bound, k, tuple(shape))
    # bounded on the side of travel, never moved against it (dx 0 counts as ccw)
    if dx > 0:
        assert min(state, bound) <= got <= bound
    else:
        assert -bound <= got <= max(state, -bound)


@settings(max_examples=400, deadline=None)
@given(seed=st.integers(0, 2**64), name=st.sampled_from(IMAGE_NAMES), signed=st.booleans())
def test_damaged_images_get_the_python_refusal_class(seed: int, name: str,
                                                     signed: bool) -> None:
    data = mutate(_image_bytes(name, signed), random.Random(seed))
    assert parse_in_c(data)[0] == python_class(data)


OBSERVER_RULES = ("observer states", "observer entries past", "observer start_mask",
                  "observer measured", "observer bound", "observer kd share",
                  "the OBSERVER flag needs")
"""The beginnings of validate_observer's refusals, one per rule."""


def test_damaged_observer_sections_get_the_python_refusal_class() -> None:
    """Every rule of validate_observer, each one alone the reason of some refusal (so a rule
    the C left out would let that image through), refused by the C parser as by Python."""
    rng = random.Random(7)
    alone: set[str] = set()
    for name in IMAGE_NAMES:
        data = _image_bytes(name, signed=False)
        for _ in range(80):
            damaged = observer_field(data, rng)
            if rng.random() < 0.3:
                damaged = observer_field(damaged, rng)
            try:
                parse_image(damaged)
                expected = "ok"
            except ImageError as exc:
                expected = exc.code
                problems = str(exc).split("; ")
                if len(problems) == 1:
                    alone.update(r for r in OBSERVER_RULES if problems[0].startswith(r))
            assert parse_in_c(damaged)[0] == expected, damaged.hex()
    assert alone == set(OBSERVER_RULES)
