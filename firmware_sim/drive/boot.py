"""The drive's boot decision from flash: which slot runs, trial images, rollback, and what may
boot at all.

**The boot rule.** A slot runs only if all of these hold:

* the boot record holds a digest for it, and the SHA-256 of the slot's stored bytes equals
  that digest. A digest is written only when the bytes passed the signature and security
  counter checks after a download (:func:`arm_trial`), or by the factory (:func:`install`),
  and it is removed before the slot is erased (:func:`forget_slot`). Bytes that failed a
  check, or were never checked, have no digest and never boot, whatever else happens
  (a rollback, a fallback from a damaged slot, a power cut);
* its image parses (header CRC, image CRC, version, layout, values) and is for this drive's
  hardware and axis;
* its security counter is not below the record's floor, the highest counter ever confirmed
  (unless the provisioning allows lower counters).

A trial image gets :data:`MAX_TRIAL_BOOTS` boots to be confirmed (the running drive confirms
it after N healthy ticks); the next boot without confirmation rolls back to the previous slot
and forgets the trial slot's digest. A slot that fails the rule hands over to the other slot
if that one passes. Without a valid boot record nothing is verified, so nothing boots: the
factory installs the first image with :func:`install`.

The signature itself is checked once, before the digest is written: the digest makes boot
need only a hash, which any MCU computes in microseconds, while it still binds the slot to
the exact bytes that were verified.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from firmware_sim.flash import (
    CONFIRMED,
    MAX_TRIAL_BOOTS,
    NO_DIGEST,
    SECTOR_SIZE,
    SLOT_BASE,
    SLOT_SECTORS,
    TRIAL,
    BootRecord,
    BootRecordExhaustedError,
    Flash,
    image_digest,
    legacy_boot_record,
    read_boot_record,
    slot_bytes,
    write_boot_record,
)
from protocol.image import ControllerImage, ImageError, parse_image

log = logging.getLogger(__name__)


class NoBootableImage(RuntimeError):  # noqa: N818
    """Neither slot holds a verified, valid image for this drive."""


@dataclass(frozen=True)
class BootResult:
    image: ControllerImage
    slot: int
    trial: bool


@dataclass(frozen=True)
class SlotRefusal:
    """Why a slot's bytes may not run here. ``code`` is the image parser's error code
    (``ImageError.code``: "truncated", "crc", "version", ...) or one of the boot rule's own:
    "wrong target", "not verified", "below security floor"."""

    slot: int
    code: str
    detail: str

    def __str__(self) -> str:
        return f"slot {self.slot}: {self.code}: {self.detail}"


def parse_slot(flash: Flash, slot: int, identity: tuple[int, int]
               ) -> ControllerImage | SlotRefusal:
    """The slot's image if it parses and is for this drive (``identity``: hardware id, axis
    id); else why not. Says nothing about whether it was verified."""
    try:
        image = parse_image(slot_bytes(flash, slot))
    except ImageError as exc:
        return SlotRefusal(slot, exc.code, str(exc))
    h = image.header
    if (h.hardware_id, h.axis_id) != identity:
        return SlotRefusal(slot, "wrong target",
                           f"image is for hardware {h.hardware_id} axis {h.axis_id}, this "
                           f"drive is hardware {identity[0]} axis {identity[1]}")
    return image


def bootable_image(flash: Flash, slot: int, record: BootRecord, identity: tuple[int, int],
                   allow_lower_counter: bool) -> ControllerImage | SlotRefusal:
    """The slot's image if the boot rule lets it run; else why not."""
    if not record.verified(slot) or image_digest(slot_bytes(flash, slot)) != \
            record.digests[slot]:
        return SlotRefusal(slot, "not verified", "its bytes are not the ones whose signature "
                           "and security counter were checked")
    image = parse_slot(flash, slot, identity)
    if isinstance(image, SlotRefusal):
        return image
    counter = image.header.security_counter
    if counter < record.security_floor and not allow_lower_counter:
        return SlotRefusal(slot, "below security floor",
                           f"security counter {counter} is below the confirmed "
                           f"{record.security_floor}")
    return image


def boot(flash: Flash, identity: tuple[int, int], allow_lower_counter: bool = False
         ) -> BootResult:
    """Decide and record what runs after this reset (``identity``: hardware id, axis id).
    A boot that must update a record whose sequence is exhausted boots nothing."""
    try:
        return _boot(flash, identity, allow_lower_counter)
    except BootRecordExhaustedError as exc:
        raise NoBootableImage(f"{exc}: nothing boots until the factory rewrites it") from None


def _boot(flash: Flash, identity: tuple[int, int], allow_lower_counter: bool) -> BootResult:
    record, _ = read_boot_record(flash)
    if record is None:
        if legacy_boot_record(flash):
            raise NoBootableImage("the flash holds an older fcpid's boot record, without "
                                  "verified digests: nothing in it may boot")
        raise NoBootableImage("no boot record: the flash holds no verified image")
    slot, trial = record.active_slot, record.state == TRIAL
    if trial:
        if record.trial_boots >= MAX_TRIAL_BOOTS:
            forgotten = record.with_digest(slot, NO_DIGEST)
            trial_slot, slot, trial = slot, record.previous_slot, False
            record = replace(record, sequence=record.sequence + 1, active_slot=slot,
                             state=CONFIRMED, trial_boots=0, previous_slot=slot,
                             digests=forgotten)
            write_boot_record(flash, record)
            log.warning("slot %d's trial image was never confirmed: rolled back to slot %d",
                        trial_slot, slot)
        else:
            record = replace(record, sequence=record.sequence + 1,
                             trial_boots=record.trial_boots + 1)
            write_boot_record(flash, record)
    image = bootable_image(flash, slot, record, identity, allow_lower_counter)
    if isinstance(image, SlotRefusal):
        other = 1 - slot
        fallback = bootable_image(flash, other, record, identity, allow_lower_counter)
        if isinstance(fallback, SlotRefusal):
            raise NoBootableImage(f"{image}; {fallback}")
        write_boot_record(flash, replace(record, sequence=record.sequence + 1,
                                         active_slot=other, state=CONFIRMED, trial_boots=0,
                                         previous_slot=other,
                                         digests=record.with_digest(slot, NO_DIGEST)))
        log.warning("%s: booted slot %d", image, other)
        return BootResult(fallback, other, False)
    return BootResult(image, slot, trial)


def confirm(flash: Flash, security_counter: int, allow_lower_counter: bool = False) -> None:
    """The running trial image (``security_counter`` its header's) proved healthy: make it
    the confirmed one and raise the security floor to its counter. With lower counters
    allowed, a confirmed downgrade sets the floor to its own counter, so it keeps booting."""
    record, _ = read_boot_record(flash)
    if record is not None and record.state == TRIAL:
        floor = (security_counter if allow_lower_counter
                 else max(record.security_floor, security_counter))
        write_boot_record(flash, replace(record, sequence=record.sequence + 1,
                                         state=CONFIRMED, trial_boots=0,
                                         previous_slot=record.active_slot,
                                         security_floor=floor))


def arm_trial(flash: Flash, new_slot: int, running_slot: int, digest: bytes) -> None:
    """After a verified download: ``new_slot``, whose verified bytes hash to ``digest``, runs
    on trial at the next boot; ``running_slot`` is the rollback target."""
    record, _ = read_boot_record(flash)
    if record is None:
        raise NoBootableImage("no boot record to arm a trial in")
    write_boot_record(flash, replace(record, sequence=record.sequence + 1,
                                     active_slot=new_slot, state=TRIAL, trial_boots=0,
                                     previous_slot=running_slot,
                                     digests=record.with_digest(new_slot, digest)))


def forget_slot(flash: Flash, slot: int, running_slot: int) -> None:
    """Before ``slot`` is erased or rewritten: remove its digest, and disarm a trial armed in
    it, so the record never names bytes that are about to change. Writes nothing when there
    is nothing to forget."""
    record, _ = read_boot_record(flash)
    if record is None:
        return
    armed = record.state == TRIAL and record.active_slot == slot
    if not armed and not record.verified(slot):
        return
    write_boot_record(flash, replace(record, sequence=record.sequence + 1,
                                     active_slot=running_slot if armed else record.active_slot,
                                     state=CONFIRMED if armed else record.state,
                                     trial_boots=0 if armed else record.trial_boots,
                                     previous_slot=running_slot if armed
                                     else record.previous_slot,
                                     digests=record.with_digest(slot, NO_DIGEST)))


def erase_slot(flash: Flash, slot: int, running_slot: int) -> None:
    """Forget ``slot`` in the boot record, then erase it (a cut in between leaves bytes that
    no longer boot, never a record naming erased or half-written bytes)."""
    forget_slot(flash, slot, running_slot)
    first = SLOT_BASE[slot] // SECTOR_SIZE
    for sector in range(first, first + SLOT_SECTORS):
        flash.erase_sector(sector)


def install(flash: Flash, image_bytes: bytes, slot: int = 0) -> None:
    """Factory programming: put a (valid) image in ``slot`` and make it the confirmed one,
    trusted as the factory's (it need not be signed); its counter becomes the floor."""
    image = parse_image(image_bytes)
    erase_slot(flash, slot, slot)
    flash.program(SLOT_BASE[slot], image_bytes)
    record, _ = read_boot_record(flash)
    digest = image_digest(slot_bytes(flash, slot))
    floor = max(record.security_floor if record else 0, image.header.security_counter)
    digests = (record.with_digest(slot, digest) if record
               else (digest, NO_DIGEST) if slot == 0 else (NO_DIGEST, digest))
    write_boot_record(flash, BootRecord((record.sequence + 1) if record else 1, slot,
                                        CONFIRMED, 0, slot, floor, digests))
