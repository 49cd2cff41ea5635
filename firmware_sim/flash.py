"""Emulated NOR flash and the drive's boot layout: two image slots (A/B) and a boot record.

Flash semantics: erase sets a whole sector to 0xFF; programming can only clear bits (new =
old & data), in aligned units of ``write_unit`` bytes. Every byte erased or programmed is written
through to the backing file at once, so after a power cut the file holds exactly what the flash
held. A power cut can be injected after any number of bytes (:meth:`Flash.power_cut_after`).

Layout: sectors 0 and 1 hold the boot record in ping-pong; slot A and slot B follow; the last
sector is the provisioning area (the drive's keys, written at the factory). The boot record is
written last and atomically: the new record goes to the sector not holding the current one, and
the valid record with the higher sequence number wins. A cut while writing it leaves the old
record in charge.
"""

from __future__ import annotations

import hashlib
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from protocol.image import TRAILER_MAGIC

SECTOR_SIZE = 4096
WRITE_UNIT = 8
SLOT_SECTORS = 4
"""16 KiB per slot: an image is about 1 KiB today, with room to grow."""
BOOT_SECTORS = (0, 1)
SLOT_BASE = {0: 2 * SECTOR_SIZE, 1: (2 + SLOT_SECTORS) * SECTOR_SIZE}
SLOT_SIZE = SLOT_SECTORS * SECTOR_SIZE
PROVISIONING_SECTOR = 2 + 2 * SLOT_SECTORS
"""After the slots, so their addresses stay where they were. A real drive keeps this in a
write-protected, read-out-protected sector (or OTP); no service reads it back."""
FLASH_SIZE = (PROVISIONING_SECTOR + 1) * SECTOR_SIZE
SLOT_NAMES = ("A", "B")


class PowerLoss(Exception):  # noqa: N818 - it is an event, not an error of the code
    """The injected power cut happened: the operation stopped part-way."""


class Flash:
    """NOR flash backed by a file (or only memory when ``path`` is None)."""

    def __init__(self, path: str | Path | None = None) -> None:
        """A file that exists is used as it is (ValueError if it has not a flash's size); a
        missing one is created erased, with mode 0600: it will hold the drive's access
        secret."""
        self.path = Path(path) if path is not None else None
        if self.path is not None and self.path.exists():
            data = self.path.read_bytes()
            if len(data) != FLASH_SIZE:
                raise ValueError(f"{self.path}: {len(data)} bytes, a flash file is "
                                 f"{FLASH_SIZE}")
            self.data = bytearray(data)
        else:
            self.data = bytearray(b"\xff" * FLASH_SIZE)
            if self.path is not None:
                os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            self._flush(0, FLASH_SIZE)
        self._budget: int | None = None
        self.bytes_written = 0

    def power_cut_after(self, nbytes: int | None) -> None:
        """Raise PowerLoss once ``nbytes`` more bytes have been erased or programmed."""
        self._budget = nbytes

    def _spend(self) -> None:
        if self._budget is not None:
            if self._budget <= 0:
                raise PowerLoss
            self._budget -= 1
        self.bytes_written += 1

    def _flush(self, start: int, end: int) -> None:
        if self.path is None:
            return
        with self.path.open("r+b") as fh:
            fh.seek(start)
            fh.write(self.data[start:end])

    def read(self, address: int, length: int) -> bytes:
        if address < 0 or address + length > FLASH_SIZE:
            raise ValueError("read outside the flash")
        return bytes(self.data[address:address + length])

    def erase_sector(self, sector: int) -> None:
        start = sector * SECTOR_SIZE
        if not 0 <= start < FLASH_SIZE:
            raise ValueError(f"no sector {sector}")
        try:
            for i in range(start, start + SECTOR_SIZE):
                self._spend()
                self.data[i] = 0xFF
        finally:
            self._flush(start, start + SECTOR_SIZE)

    def program(self, address: int, data: bytes) -> None:
        if address % WRITE_UNIT or address < 0 or address + len(data) > FLASH_SIZE:
            raise ValueError(f"program at 0x{address:x}: unaligned or outside the flash")
        padded = bytes(data) + b"\xff" * (-len(data) % WRITE_UNIT)
        try:
            for i, byte in enumerate(padded):
                self._spend()
                self.data[address + i] &= byte
        finally:
            self._flush(address, address + len(padded))


BOOT_MAGIC = b"FCB2"
LEGACY_BOOT_MAGIC = b"FCBR"
"""The boot record of fcpid before verified digests: recognised only to say so."""
BootRecordStruct = struct.Struct("<4sIBBBBI32s32sI")
"""magic, sequence u32, active slot u8, state u8, trial boots u8, previous slot u8, security
floor u32, verified digest of slot A (32), of slot B (32), CRC-32 of everything before."""
CONFIRMED, TRIAL = 1, 2
MAX_TRIAL_BOOTS = 1
"""A trial image gets one boot to prove itself; the next boot without confirmation rolls back."""
NO_DIGEST = bytes(32)
"""A slot's digest entry when nothing in it may boot (erased, refused, or never verified)."""


def image_digest(stored: bytes) -> bytes:
    """SHA-256 of a slot's stored bytes (image and signature trailer, as downloaded): what the
    boot record binds a verified slot to."""
    return hashlib.sha256(stored).digest()


@dataclass(frozen=True)
class BootRecord:
    """Which slot runs, whether on trial, and what may boot at all.

    ``digests[slot]`` is the SHA-256 of the bytes that passed the signature and counter
    checks in that slot (or that the factory installed); a slot whose bytes do not hash to
    it never boots. ``security_floor`` is the highest security counter ever confirmed: no
    image below it is accepted or booted (unless the provisioning allows lower counters)."""

    sequence: int
    active_slot: int
    state: int
    trial_boots: int
    previous_slot: int
    security_floor: int = 0
    digests: tuple[bytes, bytes] = (NO_DIGEST, NO_DIGEST)

    def encode(self) -> bytes:
        body = BootRecordStruct.pack(BOOT_MAGIC, self.sequence, self.active_slot, self.state,
                                     self.trial_boots, self.previous_slot, self.security_floor,
                                     *self.digests, 0)[:-4]
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def decode(cls, data: bytes) -> BootRecord | None:
        raw = data[:BootRecordStruct.size]
        magic, seq, slot, state, trials, previous, floor, digest_a, digest_b, crc = \
            BootRecordStruct.unpack(raw)
        if magic != BOOT_MAGIC or zlib.crc32(raw[:-4]) != crc or slot not in (0, 1) \
                or state not in (CONFIRMED, TRIAL) or previous not in (0, 1):
            return None
        return cls(seq, slot, state, trials, previous, floor, (digest_a, digest_b))

    def verified(self, slot: int) -> bool:
        return self.digests[slot] != NO_DIGEST

    def with_digest(self, slot: int, digest: bytes) -> tuple[bytes, bytes]:
        """The digest pair with ``slot``'s entry replaced."""
        return (digest, self.digests[1]) if slot == 0 else (self.digests[0], digest)


def legacy_boot_record(flash: Flash) -> bool:
    """A sector of the boot-record pair starts with an older fcpid's magic."""
    return any(flash.read(sector * SECTOR_SIZE, 4) == LEGACY_BOOT_MAGIC
               for sector in BOOT_SECTORS)


def read_boot_record(flash: Flash) -> tuple[BootRecord | None, int]:
    """(newest valid record, sector it is in); (None, -1) on a blank or corrupt pair."""
    best, where = None, -1
    for sector in BOOT_SECTORS:
        rec = BootRecord.decode(flash.read(sector * SECTOR_SIZE, BootRecordStruct.size))
        if rec is not None and (best is None or rec.sequence > best.sequence):
            best, where = rec, sector
    return best, where


MAX_SEQUENCE = 0xFFFF_FFFF
"""The boot record's sequence is a u32: a record there cannot be superseded."""


class BootRecordExhaustedError(ValueError):
    """The current boot record's sequence is at its maximum: no newer record can win."""


def write_boot_record(flash: Flash, record: BootRecord) -> None:
    """Write ``record`` atomically: into the sector not holding the current record. A
    sequence beyond the u32 (only a hostile flash gets there) is refused before anything is
    erased."""
    if record.sequence > MAX_SEQUENCE:
        raise BootRecordExhaustedError("the boot record's sequence is exhausted")
    _, current = read_boot_record(flash)
    target = BOOT_SECTORS[1] if current == BOOT_SECTORS[0] else BOOT_SECTORS[0]
    flash.erase_sector(target)
    flash.program(target * SECTOR_SIZE, record.encode())


def slot_bytes(flash: Flash, slot: int) -> bytes:
    """The image stored in ``slot`` with its signature trailer, cut to the length the header
    declares plus the trailer's total (or raw if that cannot be read). Knows only the two
    length fields: what they delimit is checked by the image parser."""
    raw = flash.read(SLOT_BASE[slot], SLOT_SIZE)
    length = struct.unpack_from("<I", raw, 12)[0]
    if not 0 < length <= SLOT_SIZE:
        return raw
    if length + 4 <= SLOT_SIZE:
        magic, total = struct.unpack_from("<HH", raw, length)
        if magic == TRAILER_MAGIC and length + total <= SLOT_SIZE:
            return raw[:length + total]
    return raw[:length]


PROVISIONING_MAGIC = b"FCPV"
ProvisioningStruct = struct.Struct("<4sHH32s32sI")
"""magic, version u16, flags u16, Ed25519 public key (32), access secret (32), CRC-32."""
PROVISIONING_VERSION = 1
ALLOW_LOWER_SECURITY_COUNTER = 0x0001


@dataclass(frozen=True)
class Provisioning:
    """What a drive is given at the factory: the key that signs its images (public half), its
    own security-access secret, and whether it may take an image with a lower security
    counter than the one it runs."""

    signing_public_key: bytes
    access_secret: bytes
    allow_lower_security_counter: bool = False

    def __post_init__(self) -> None:
        if len(self.signing_public_key) != 32 or len(self.access_secret) != 32:
            raise ValueError("provisioning needs a 32-byte public key and a 32-byte secret")

    def encode(self) -> bytes:
        flags = ALLOW_LOWER_SECURITY_COUNTER if self.allow_lower_security_counter else 0
        body = ProvisioningStruct.pack(PROVISIONING_MAGIC, PROVISIONING_VERSION, flags,
                                       self.signing_public_key, self.access_secret, 0)[:-4]
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def decode(cls, data: bytes) -> Provisioning | None:
        raw = data[:ProvisioningStruct.size]
        magic, version, flags, public, secret, crc = ProvisioningStruct.unpack(raw)
        if magic != PROVISIONING_MAGIC or version != PROVISIONING_VERSION \
                or zlib.crc32(raw[:-4]) != crc:
            return None
        return cls(public, secret, bool(flags & ALLOW_LOWER_SECURITY_COUNTER))


def read_provisioning(flash: Flash) -> Provisioning | None:
    """The drive's provisioning (None: never provisioned, or the record is damaged)."""
    return Provisioning.decode(flash.read(PROVISIONING_SECTOR * SECTOR_SIZE,
                                          ProvisioningStruct.size))


def write_provisioning(flash: Flash, provisioning: Provisioning) -> None:
    """Factory step: (re)write the provisioning area."""
    flash.erase_sector(PROVISIONING_SECTOR)
    flash.program(PROVISIONING_SECTOR * SECTOR_SIZE, provisioning.encode())
