"""The drive built for the STM32G474 on the emulated board (firmware/stm32g4.py): its flash
driver, written against the part's registers, runs on the modelled flash controller in front
of the Python drive's flash, and its boot decides and writes what the Python drive's does,
power cuts (the emulator stopped mid-operation) included; its sizes fit the part."""

from __future__ import annotations

import pytest

from firmware.stm32g4 import (
    CR_LOCK,
    CR_PG,
    OPTR_DBANK,
    OPTR_SINGLE_BANK,
    SR_PROGERR,
    SR_WRPERR,
    EmulatedG4Board,
)
from firmware_sim.drive import boot as pyboot
from firmware_sim.flash import SLOT_BASE, Flash, PowerLoss, image_digest, slot_bytes
from host.params import ControllerParams
from tests.firmware.test_boot import (
    IDENTITY,
    Images,
    _flash,
    boot_images,
    op_boot,
    op_download,
    op_install,
    op_unverified_write,
    python_boot,
)

G4_RAM_BYTES = 96 * 1024
SR_OPTVERR = 1 << 15
G4_PROGRAM_FLASH_BYTES = 468 * 1024


@pytest.fixture(scope="module")
def images(reference_params: ControllerParams) -> Images:
    return boot_images(reference_params)


def g4_boot(data: bytes) -> tuple[tuple, bytes]:
    flash = _flash(data)
    result = EmulatedG4Board(flash).boot(IDENTITY)
    assert result is not None
    if result.status == "ok":
        return ("ok", result.slot, result.trial), bytes(flash.data)
    if result.status == "no image":
        return ("no image", *result.refusals), bytes(flash.data)
    return (result.status,), bytes(flash.data)


def assert_same_boot_on_the_board(data: bytes) -> tuple:
    expected, python_flash = python_boot(data, False)
    got, board_flash = g4_boot(data)
    assert got == expected
    assert board_flash == python_flash
    return got


def _states(images: Images) -> list[bytes]:
    """Flash states of a drive's life: factory, trial, rollback, fallback, refusals."""
    states = [bytes(Flash(None).data)]
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    states.append(bytes(flash.data))
    op_download(flash, images, 4, 1)
    states.append(bytes(flash.data))
    op_boot(flash, images, 0, 0)
    states.append(bytes(flash.data))
    damaged = bytearray(states[2])
    damaged[SLOT_BASE[1] + 200] ^= 0x10
    states.append(bytes(damaged))
    flash = _flash(states[2])
    op_unverified_write(flash, images, 5, 0)  # A rewritten without a digest: B's trial runs
    states.append(bytes(flash.data))
    flash.data[SLOT_BASE[1] + 200] ^= 0x10    # and B's bytes altered: nothing may boot
    states.append(bytes(flash.data))
    return states


def test_the_board_boots_as_the_python_drive_on_every_state_of_a_drives_life(
        images: Images) -> None:
    outcomes = [assert_same_boot_on_the_board(state) for state in _states(images)]
    assert outcomes == [("no record",), ("ok", 0, False), ("ok", 1, True), ("ok", 0, False),
                        ("ok", 0, False), ("ok", 1, True),
                        ("no image", "not verified", "not verified")]


def test_a_power_cut_stops_the_board_where_the_python_drive_stops(images: Images) -> None:
    trial = _states(images)[2]  # the trial boot writes a record: erase, then program
    reference = _flash(trial)
    pyboot.boot(reference, IDENTITY)
    total = reference.bytes_written
    cuts = sorted({round(i * (total - 1) / 23) for i in range(24)} | {1, 4095, 4096, 4097})
    assert len(cuts) >= 20
    for cut in cuts:
        expected = _flash(trial)
        expected.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            pyboot.boot(expected, IDENTITY)
        flash = _flash(trial)
        flash.power_cut_after(cut)
        assert EmulatedG4Board(flash).boot(IDENTITY) is None  # the CPU stopped in it
        assert bytes(flash.data) == bytes(expected.data), cut
        outcome = assert_same_boot_on_the_board(bytes(flash.data))  # power back: boot again
        assert outcome[0] == "ok"
        assert image_digest(slot_bytes(flash, outcome[1])) in {
            image_digest(slot_bytes(_flash(trial), 0)), image_digest(slot_bytes(_flash(trial), 1))}


def test_the_flash_controller_refuses_what_the_part_refuses(images: Images) -> None:
    trial = _states(images)[2]  # its boot must write a record
    flash = _flash(trial)
    board = EmulatedG4Board(flash)
    controller = board.controller
    assert controller.cr & CR_LOCK
    controller.write_region(board.uc, SLOT_BASE[0], 4, 0, None)  # locked: refused
    assert controller.sr & SR_WRPERR and bytes(flash.data) == trial
    controller.write_register(board.uc, 0x08, 4, 0x1234_5678, None)  # a wrong key
    controller.write_register(board.uc, 0x08, 4, 0x4567_0123, None)
    controller.write_register(board.uc, 0x08, 4, 0xCDEF_89AB, None)
    assert controller.cr & CR_LOCK  # stays locked until reset
    result = board.boot(IDENTITY)
    assert result is not None and result.status == "flash failed"  # refused, never a hang
    assert bytes(flash.data) == trial


def test_a_programmed_double_word_is_not_programmed_again(images: Images) -> None:
    flash = _flash(_states(images)[1])
    board = EmulatedG4Board(flash)
    controller = board.controller
    for key in (0x4567_0123, 0xCDEF_89AB):
        controller.write_register(board.uc, 0x08, 4, key, None)
    controller.write_register(board.uc, 0x14, 4, CR_PG, None)
    before = bytes(flash.data)
    controller.write_region(board.uc, SLOT_BASE[0], 4, 0x0F0F_0F0F, None)  # the header's
    controller.write_region(board.uc, SLOT_BASE[0] + 4, 4, 0x0F0F_0F0F, None)
    assert controller.sr & SR_PROGERR and bytes(flash.data) == before


def test_a_part_left_in_dual_bank_mode_has_its_writes_refused(images: Images) -> None:
    trial = _states(images)[2]
    flash = _flash(trial)
    result = EmulatedG4Board(flash, optr=OPTR_SINGLE_BANK | OPTR_DBANK).boot(IDENTITY)
    assert result is not None and result.status == "flash failed"
    assert bytes(flash.data) == trial  # no page of another bank layout erased
    confirmed = _states(images)[1]  # a boot that needs no write still boots
    result = EmulatedG4Board(_flash(confirmed), optr=OPTR_SINGLE_BANK | OPTR_DBANK).boot(
        IDENTITY)
    assert result is not None and result.status == "ok"


def test_a_flag_left_from_before_does_not_fail_the_next_operation(images: Images) -> None:
    trial = _states(images)[2]
    expected, python_flash = python_boot(trial, False)
    flash = _flash(trial)
    board = EmulatedG4Board(flash)
    board.controller.sr |= SR_OPTVERR  # as some parts leave it at power-on
    result = board.boot(IDENTITY)
    assert result is not None and ("ok", result.slot, result.trial) == expected
    assert bytes(flash.data) == python_flash


def test_the_build_fits_the_part_and_states_its_costs(images: Images) -> None:
    board = EmulatedG4Board(_flash(_states(images)[2]))
    result = board.boot(IDENTITY)
    assert result is not None and result.status == "ok"
    sizes = board.sizes()
    assert 0 < sizes["flash"] < G4_PROGRAM_FLASH_BYTES
    assert sizes["ram_static"] + board.stack_bytes() < G4_RAM_BYTES
    assert 10_000 < result.instructions < 2_000_000  # a hash of the slot, a parse, a record
