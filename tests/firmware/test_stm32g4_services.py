"""The C drive's services in the STM32G474 build, on the emulated board: a deployment
received by the binary for the part (its flash writes through the modelled flash controller,
its seeds from the modelled RNG) answers as the Python drive does and writes the same flash,
and a power cut anywhere in it leaves a flash from which that binary boots only an image that
passed verification: the factory's, or the new one once it was armed."""

from __future__ import annotations

import random

import pytest

from firmware.stm32g4 import EmulatedG4Board
from firmware.uds import DriveFacts
from firmware_sim.drive import boot as pyboot
from firmware_sim.drive.services import UdsServer
from firmware_sim.flash import SLOT_BASE, Flash, PowerLoss, image_digest, slot_bytes
from host.params import ControllerParams
from protocol import uds
from protocol.frames import DriveState
from protocol.uds import Nrc
from tests.firmware.test_uds_server import (
    IDENTITY,
    PythonDrive,
    World,
    _blocks,
    _drive,
    make_world,
)
from tests.keys import ACCESS_SECRET


@pytest.fixture(scope="module")
def world(reference_params: ControllerParams) -> World:
    return make_world(reference_params)


def _start_flash(world: World) -> bytes:
    return bytes(_drive(world).flash.data)  # provisioned, the factory image confirmed in A


def _deployment(data: bytes) -> list:
    """The requests of a deployment of ``data``; "key" stands for the key of the last seed."""
    return [b"\x10\x02", b"\x27\x01", "key", b"\x31\x01\xff\x00",
            b"\x34\x00\x44" + SLOT_BASE[1].to_bytes(4, "big") + len(data).to_bytes(4, "big"),
            *(bytes((0x36, n & 0xFF)) + block for n, block in enumerate(_blocks(data), 1)),
            b"\x37", b"\x31\x01\xff\x01"]


def _run(send, data: bytes) -> list[bytes | None]:
    """Send a deployment through ``send(request) -> response``; stops at a None (power cut)."""
    answers: list[bytes | None] = []
    seed = b""
    for request in _deployment(data):
        if request == "key":
            request = b"\x27\x02" + uds.security_key(seed, ACCESS_SECRET)
        answer = send(request)
        answers.append(answer)
        if answer is None:
            break
        if answer[:2] == b"\x67\x01":
            seed = answer[2:]
    return answers


def _board(flash: Flash) -> EmulatedG4Board:
    board = EmulatedG4Board(flash, count_instructions=False,
                            random_bytes=random.Random(7).randbytes)
    result = board.boot(IDENTITY)
    assert result is not None and result.status == "ok"
    board.start_services(IDENTITY)
    return board


def _python(flash: Flash, world: World) -> UdsServer:
    facts = DriveFacts(int(DriveState.SWITCH_ON_DISABLED), 0, False, True, IDENTITY,
                       world.factory.header.security_counter)
    return UdsServer(PythonDrive(flash, facts, world.factory, random.Random(7).randbytes))


@pytest.mark.parametrize("name", ["signed", "unsigned", "lower counter"])
def test_a_deployment_on_the_part_answers_and_writes_as_the_python_drive(
        world: World, name: str) -> None:
    start = _start_flash(world)
    python_flash, board_flash = Flash(None), Flash(None)
    python_flash.data[:] = board_flash.data[:] = start
    server = _python(python_flash, world)
    board = _board(board_flash)
    data = world.downloads[name]
    assert _run(lambda r: board.request(r, 0), data) == _run(lambda r: server.handle(r, 0),
                                                              data)
    assert bytes(board_flash.data) == bytes(python_flash.data)
    armed = pyboot.read_boot_record(board_flash)[0]
    assert armed is not None and (armed.state == 2) == (name == "signed")


def test_a_power_cut_anywhere_in_a_deployment_to_the_part_boots_a_verified_image(
        world: World) -> None:
    start = _start_flash(world)
    data = world.downloads["signed"]
    reference = Flash(None)
    reference.data[:] = start
    server = _python(reference, world)
    written_before = reference.bytes_written
    _run(lambda r: server.handle(r, 0), data)
    total = reference.bytes_written - written_before
    trusted = {image_digest(slot_bytes(reference, 0)), image_digest(slot_bytes(reference, 1))}
    cuts = sorted({round(i * (total - 1) / 21) for i in range(22)} | {1})
    assert len(cuts) >= 20
    booted_new = 0
    for cut in cuts:
        expected = Flash(None)
        expected.data[:] = start
        python_server = _python(expected, world)
        expected.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            _run(lambda r, s=python_server: s.handle(r, 0), data)
        flash = Flash(None)
        flash.data[:] = start
        board = _board(flash)
        flash.power_cut_after(cut)
        assert _run(lambda r, b=board: b.request(r, 0), data)[-1] is None  # the CPU stopped
        assert bytes(flash.data) == bytes(expected.data), cut
        flash.power_cut_after(None)
        result = EmulatedG4Board(flash, count_instructions=False).boot(IDENTITY)
        assert result is not None and result.status == "ok", cut
        assert image_digest(slot_bytes(flash, result.slot)) in trusted, cut
        booted_new += result.slot == 1
    assert 0 < booted_new < len(cuts)  # cuts after the arming boot the new image on trial


def test_a_failed_random_source_refuses_the_seed_and_offers_none(world: World) -> None:
    flash = Flash(None)
    flash.data[:] = _start_flash(world)
    board = _board(flash)
    assert board.request(b"\x10\x02", 0) == b"\x50\x02\x00\x32\x01\xf4"
    board.clocks.fail_next = True
    assert board.request(b"\x27\x01", 0) == bytes((0x7F, 0x27, Nrc.CONDITIONS_NOT_CORRECT))
    assert board.request(b"\x27\x02" + bytes(16), 0) == bytes(
        (0x7F, 0x27, Nrc.REQUEST_SEQUENCE_ERROR))  # no seed was offered
    assert board.request(b"\x27\x01", 0)[:2] == b"\x67\x01"  # the restarted generator serves
