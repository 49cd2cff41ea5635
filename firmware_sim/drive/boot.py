"""The drive's boot decision from flash: which slot runs, trial images, rollback.

A slot runs only if its image parses (header CRC, image CRC, version, layout, values) and is
for this drive's hardware and axis. A trial image gets :data:`MAX_TRIAL_BOOTS` boots to be
confirmed (the running drive confirms it after N healthy ticks); the next boot without
confirmation rolls back to the previous slot. With no valid record, the first valid slot runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_sim.flash import (
    CONFIRMED,
    MAX_TRIAL_BOOTS,
    SLOT_BASE,
    SLOT_SECTORS,
    TRIAL,
    BootRecord,
    Flash,
    read_boot_record,
    slot_bytes,
    write_boot_record,
)
from protocol.image import ControllerImage, ImageError, parse_image


class NoBootableImage(RuntimeError):  # noqa: N818
    """Neither slot holds a valid image for this drive."""


@dataclass(frozen=True)
class BootResult:
    image: ControllerImage
    slot: int
    trial: bool
    note: str


def slot_image(flash: Flash, slot: int, hardware_id: int, axis_id: int
               ) -> tuple[ControllerImage | None, str]:
    """The slot's image if it may run here, else (None, why)."""
    try:
        image = parse_image(slot_bytes(flash, slot))
    except ImageError as exc:
        return None, f"slot {slot}: {exc.code}: {exc}"
    h = image.header
    if (h.hardware_id, h.axis_id) != (hardware_id, axis_id):
        return None, (f"slot {slot}: image is for hardware {h.hardware_id} axis {h.axis_id}, "
                      f"this drive is hardware {hardware_id} axis {axis_id}")
    return image, ""


def boot(flash: Flash, hardware_id: int, axis_id: int) -> BootResult:
    """Decide and record what runs after this reset."""
    record, _ = read_boot_record(flash)
    if record is None:
        for slot in (0, 1):
            image, _why = slot_image(flash, slot, hardware_id, axis_id)
            if image is not None:
                write_boot_record(flash, BootRecord(1, slot, CONFIRMED, 0, slot))
                return BootResult(image, slot, False, "no boot record: first valid slot")
        raise NoBootableImage("no boot record and no valid image in either slot")
    slot, trial, note = record.active_slot, record.state == TRIAL, ""
    if trial:
        if record.trial_boots >= MAX_TRIAL_BOOTS:
            slot, trial = record.previous_slot, False
            write_boot_record(flash, BootRecord(record.sequence + 1, slot, CONFIRMED, 0, slot))
            note = "trial image never confirmed: rolled back"
        else:
            write_boot_record(flash, BootRecord(record.sequence + 1, slot, TRIAL,
                                                record.trial_boots + 1, record.previous_slot))
    image, why = slot_image(flash, slot, hardware_id, axis_id)
    if image is None:
        other = 1 - slot
        image, why_other = slot_image(flash, other, hardware_id, axis_id)
        if image is None:
            raise NoBootableImage(f"{why}; {why_other}")
        current, _ = read_boot_record(flash)
        write_boot_record(flash, BootRecord((current or record).sequence + 1, other, CONFIRMED,
                                            0, other))
        return BootResult(image, other, False, f"{why}: booted slot {other}")
    return BootResult(image, slot, trial, note)


def confirm(flash: Flash) -> None:
    """The running trial image proved healthy: make it the confirmed one."""
    record, _ = read_boot_record(flash)
    if record is not None and record.state == TRIAL:
        write_boot_record(flash, BootRecord(record.sequence + 1, record.active_slot, CONFIRMED,
                                            0, record.active_slot))


def arm_trial(flash: Flash, new_slot: int) -> None:
    """After a verified download: the next boot runs ``new_slot`` on trial."""
    record, _ = read_boot_record(flash)
    previous = record.active_slot if record is not None else 1 - new_slot
    sequence = record.sequence + 1 if record is not None else 1
    write_boot_record(flash, BootRecord(sequence, new_slot, TRIAL, 0, previous))


def active_slot(flash: Flash) -> int:
    record, _ = read_boot_record(flash)
    return record.active_slot if record is not None else 0


def install(flash: Flash, image_bytes: bytes, slot: int = 0) -> None:
    """Factory programming: put a (valid) image in ``slot`` and make it the confirmed one."""
    parse_image(image_bytes)
    first = SLOT_BASE[slot] // 4096
    for sector in range(first, first + SLOT_SECTORS):
        flash.erase_sector(sector)
    flash.program(SLOT_BASE[slot], image_bytes)
    record, _ = read_boot_record(flash)
    write_boot_record(flash, BootRecord((record.sequence + 1) if record else 1, slot,
                                        CONFIRMED, 0, slot))
