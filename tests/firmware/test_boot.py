"""The C bootloader (firmware/src/fcpid_boot.c) against its reference model, the Python
drive's boot (firmware_sim/drive/boot.py): on the same flash, over every sequence of factory
installs, downloads, trials, confirmations, erasures, reboots and damage hypothesis finds, it
decides the same slot, refuses for the same reasons and leaves the same flash byte for byte,
and a power cut at any of the points sampled over its own writes (40 per write) or over a
download (30) leaves what the Python drive's cut leaves, from which it boots only verified
bytes."""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware.boot import HostBootloader
from firmware_sim.drive import boot as pyboot
from firmware_sim.flash import (
    BOOT_SECTORS,
    LEGACY_BOOT_MAGIC,
    SECTOR_SIZE,
    SLOT_BASE,
    Flash,
    PowerLoss,
    image_digest,
    slot_bytes,
)
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.image import ControllerImage
from tests.keys import signed

IDENTITY = (1, 0)


def _variant(params: ControllerParams, kp: float, counter: int, hardware: int = IDENTITY[0],
             axis: int = IDENTITY[1]) -> ControllerImage:
    image = build_controller_image(replace(params, kp=kp))
    return replace(image, header=replace(image.header, security_counter=counter,
                                         hardware_id=hardware, axis_id=axis), _encoded=b"")


class Images(list):
    """The stored images the operations choose from (shown by count in a failure report)."""

    def __repr__(self) -> str:
        return f"<{len(self)} images>"


def boot_images(reference_params: ControllerParams) -> Images:
    """Stored images: the drive's (counters 1-4, signed and not), another axis's, another
    hardware's."""
    ours = [_variant(reference_params, 6.0 + c / 2, c).to_bytes() for c in range(1, 5)]
    return Images([*ours, signed(ours[2]), _variant(reference_params, 6.2, 3, axis=1).to_bytes(),
                   _variant(reference_params, 6.3, 3, hardware=2).to_bytes()])


@pytest.fixture(scope="module")
def images(reference_params: ControllerParams) -> Images:
    return boot_images(reference_params)


def _flash(data: bytes) -> Flash:
    flash = Flash(None)
    flash.data[:] = data
    return flash


def python_boot(data: bytes, allow_lower: bool) -> tuple[tuple, bytes]:
    """(outcome, flash after) of the Python drive's boot; the outcome in the C result's
    terms."""
    flash = _flash(data)
    try:
        result = pyboot.boot(flash, IDENTITY, allow_lower)
    except pyboot.NoBootableImage as exc:
        text = str(exc)
        if text.startswith("no boot record"):
            return ("no record",), bytes(flash.data)
        if "older fcpid" in text:
            return ("legacy record",), bytes(flash.data)
        if "sequence is exhausted" in text:
            return ("sequence exhausted",), bytes(flash.data)
        codes = dict(re.findall(r"slot ([01]): ([a-z ]+?): ", text))
        return ("no image", codes.get("0"), codes.get("1")), bytes(flash.data)
    return ("ok", result.slot, result.trial), bytes(flash.data)


def c_boot(data: bytes, allow_lower: bool) -> tuple[tuple, bytes]:
    boot = HostBootloader(data)
    result = boot.boot(IDENTITY, allow_lower)
    if result.status == "no image":
        return ("no image", *result.refusals), boot.flash
    if result.status == "ok":
        return ("ok", result.slot, result.trial), boot.flash
    return (result.status,), boot.flash


def assert_same_boot(data: bytes, allow_lower: bool = False) -> tuple:
    expected, python_flash = python_boot(data, allow_lower)
    got, c_flash = c_boot(data, allow_lower)
    assert got == expected
    assert c_flash == python_flash, "the C boot wrote other bytes than the Python boot"
    return got


# ---- operations on a flash, as the factory, a download, the running drive and damage do ----

def op_install(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    pyboot.install(flash, images[image], slot)


def op_download(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    """What the programming services do with a verified download into the other slot (a
    drive without a boot record cannot arm it)."""
    pyboot.erase_slot(flash, slot, 1 - slot)
    flash.program(SLOT_BASE[slot], images[image])
    if pyboot.read_boot_record(flash)[0] is not None:
        pyboot.arm_trial(flash, slot, 1 - slot, image_digest(slot_bytes(flash, slot)))


def op_unverified_write(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    """Bytes written into a slot without a digest: a download that failed its checks."""
    pyboot.erase_slot(flash, slot, 1 - slot)
    flash.program(SLOT_BASE[slot], images[image])


def op_boot(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    try:
        pyboot.boot(flash, IDENTITY, bool(image & 1))
    except pyboot.NoBootableImage:
        pass


def op_confirm(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    pyboot.confirm(flash, image, bool(slot))


def op_damage(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    """One byte changed in a slot's stored image or in a boot sector."""
    where = [SLOT_BASE[slot] + 13 * image + 40, BOOT_SECTORS[slot] * SECTOR_SIZE + 5 * image]
    address = where[image % 2]
    flash.data[address] ^= 0x5A


def op_legacy(flash: Flash, images: list[bytes], image: int, slot: int) -> None:
    flash.erase_sector(BOOT_SECTORS[slot])
    flash.program(BOOT_SECTORS[slot] * SECTOR_SIZE, LEGACY_BOOT_MAGIC)


OPERATIONS = (op_install, op_download, op_unverified_write, op_boot, op_confirm, op_damage,
              op_legacy)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(steps=st.lists(st.tuples(st.sampled_from(OPERATIONS), st.integers(0, 6),
                                st.integers(0, 1)), max_size=6),
       allow_lower=st.booleans())
def test_the_c_boot_decides_and_writes_what_the_python_boot_does(
        images: list[bytes], steps: list, allow_lower: bool) -> None:
    flash = Flash(None)
    for operation, image, slot in steps:
        operation(flash, images, image, slot)
        assert_same_boot(bytes(flash.data), allow_lower)


def test_every_outcome_of_the_rule_is_reached_and_agrees(images: list[bytes]) -> None:
    seen = set()
    flash = Flash(None)
    seen.add(assert_same_boot(bytes(flash.data))[0])  # blank: no record
    op_install(flash, images, 1, 0)
    assert assert_same_boot(bytes(flash.data)) == ("ok", 0, False)
    op_download(flash, images, 4, 1)  # signed counter 3 on trial in B
    assert assert_same_boot(bytes(flash.data)) == ("ok", 1, True)
    trial = bytes(flash.data)
    op_boot(flash, images, 0, 0)      # its one trial boot used: the next rolls back to A
    assert assert_same_boot(bytes(flash.data)) == ("ok", 0, False)
    damaged = bytearray(trial)
    damaged[SLOT_BASE[1] + 100] ^= 1  # the trial slot's bytes changed after verification
    assert assert_same_boot(bytes(damaged)) == ("ok", 0, False)
    flash = _flash(trial)
    op_unverified_write(flash, images, 5, 0)  # the fallback slot: another axis, no digest
    damaged = bytearray(flash.data)
    damaged[SLOT_BASE[1] + 100] ^= 1
    assert assert_same_boot(bytes(damaged)) == ("no image", "not verified", "not verified")
    flash = Flash(None)
    op_install(flash, images, 5, 0)   # the factory installed another axis's image
    assert assert_same_boot(bytes(flash.data)) == ("no image", "wrong target", "not verified")
    flash = Flash(None)
    op_install(flash, images, 3, 0)   # counter 4, then a record floor above it
    record, _ = pyboot.read_boot_record(flash)
    assert record is not None
    pyboot.write_boot_record(flash, replace(record, sequence=record.sequence + 1,
                                            security_floor=9))
    assert assert_same_boot(bytes(flash.data)) == ("no image", "below security floor",
                                                   "not verified")
    assert assert_same_boot(bytes(flash.data), allow_lower=True) == ("ok", 0, False)
    op_legacy(flash, images, 0, 0)
    op_legacy(flash, images, 0, 1)
    assert assert_same_boot(bytes(flash.data)) == ("legacy record",)


def _record_with(fields: dict) -> bytes:
    body = struct.pack("<4sIBBBBI32s32s", *fields.values())
    return body + struct.pack("<I", zlib.crc32(body))


@settings(max_examples=300, deadline=None)
@given(sequence=st.integers(0, 0xFFFFFFFF), active=st.integers(0, 3), state=st.integers(0, 3),
       trials=st.integers(0, 255), previous=st.integers(0, 3), floor=st.integers(0, 2**32 - 1),
       digest=st.sampled_from(["none", "slot", "random"]), crc_ok=st.booleans(),
       sector=st.sampled_from(BOOT_SECTORS))
def test_a_hostile_boot_record_is_read_as_the_python_drive_reads_it(
        sequence: int, active: int, state: int, trials: int, previous: int, floor: int,
        digest: str, crc_ok: bool, sector: int) -> None:
    flash = Flash(None)
    flash.program(SLOT_BASE[0], b"\x00" * 64)
    digests = {"none": bytes(32), "slot": image_digest(slot_bytes(flash, 0)),
               "random": bytes(range(32))}[digest]
    raw = bytearray(_record_with({"magic": b"FCB2", "sequence": sequence, "active": active,
                                  "state": state, "trials": trials, "previous": previous,
                                  "floor": floor, "a": digests, "b": digests}))
    if not crc_ok:
        raw[-1] ^= 0xFF
    flash.program(sector * SECTOR_SIZE, bytes(raw))
    assert_same_boot(bytes(flash.data))


def _cut_everywhere(data: bytes, run_python, run_c, points: int) -> int:
    """Cut the power at ``points`` places spread over the bytes the operation writes; each cut
    must leave the same flash from the Python model and the C code. Returns the cuts made."""
    flash = _flash(data)
    run_python(flash)
    total = flash.bytes_written
    cuts = sorted({round(i * (total - 1) / (points - 1)) for i in range(points)} | {1})
    for cut in cuts:
        flash = _flash(data)
        flash.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            run_python(flash)
        c = HostBootloader(data)
        c.power_cut_after(cut)
        run_c(c)
        assert c.power_lost
        assert c.flash == bytes(flash.data), f"a cut after {cut} of {total} bytes"
        outcome = assert_same_boot(c.flash)
        assert outcome[0] == "ok", outcome
    return len(cuts)


def test_a_power_cut_in_the_c_boots_own_record_writes_leaves_the_python_drives_flash(
        images: list[bytes]) -> None:
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    op_download(flash, images, 4, 1)
    trial = bytes(flash.data)
    n = _cut_everywhere(trial, lambda f: pyboot.boot(f, IDENTITY),
                        lambda c: c.boot(IDENTITY), points=40)   # counting the trial boot
    op_boot(flash, images, 0, 0)
    n += _cut_everywhere(bytes(flash.data), lambda f: pyboot.boot(f, IDENTITY),
                         lambda c: c.boot(IDENTITY), points=40)  # the rollback
    assert n >= 80


def test_a_power_cut_anywhere_in_a_download_leaves_a_flash_the_c_boot_boots_verified(
        images: list[bytes]) -> None:
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    before = bytes(flash.data)
    trusted = {image_digest(slot_bytes(flash, 0))}
    flash = _flash(before)
    op_download(flash, images, 4, 1)
    trusted.add(image_digest(slot_bytes(flash, 1)))
    total = flash.bytes_written
    cuts = [round(i * (total - 1) / 29) for i in range(30)]
    for cut in cuts:
        flash = _flash(before)
        flash.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            op_download(flash, images, 4, 1)
        outcome = assert_same_boot(bytes(flash.data))
        assert outcome[0] == "ok", (cut, outcome)
        assert image_digest(slot_bytes(flash, outcome[1])) in trusted, cut


def test_the_c_record_updates_write_what_the_python_ones_do(images: list[bytes]) -> None:
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    op_download(flash, images, 4, 1)
    data = bytes(flash.data)
    digest = image_digest(slot_bytes(flash, 1))
    for python_update, c_update in (
            (lambda f: pyboot.confirm(f, 3), lambda c: c.confirm(3)),
            (lambda f: pyboot.confirm(f, 1, True), lambda c: c.confirm(1, True)),
            (lambda f: pyboot.erase_slot(f, 1, 0), lambda c: c.erase_slot(1, 0)),
            (lambda f: pyboot.erase_slot(f, 0, 1), lambda c: c.erase_slot(0, 1)),
            (lambda f: pyboot.arm_trial(f, 0, 1, digest), lambda c: c.arm_trial(0, 1, digest))):
        flash = _flash(data)
        python_update(flash)
        c = HostBootloader(data)
        assert c_update(c) == 0
        assert c.flash == bytes(flash.data)


def test_a_record_at_the_last_sequence_boots_nothing_that_needs_a_write_and_erases_nothing(
        images: list[bytes]) -> None:
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    op_download(flash, images, 4, 1)
    record, _ = pyboot.read_boot_record(flash)
    assert record is not None
    pyboot.write_boot_record(flash, replace(record, sequence=0xFFFF_FFFF))
    data = bytes(flash.data)
    assert assert_same_boot(data) == ("sequence exhausted",)
    assert c_boot(data, False)[1] == data
    flash = Flash(None)
    op_install(flash, images, 1, 0)
    record, _ = pyboot.read_boot_record(flash)
    assert record is not None
    pyboot.write_boot_record(flash, replace(record, sequence=0xFFFF_FFFF))
    assert assert_same_boot(bytes(flash.data)) == ("ok", 0, False)  # needs no write: boots
