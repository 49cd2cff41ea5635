"""The emulated board: the STM32G474 drive build (``boards/stm32g4/``) under unicorn, with the
part's flash controller modelled register by register (RM0440 section 3.7) in front of a
``firmware_sim.flash.Flash`` — the same flash, and flash file, the Python drive uses. The
binary that runs here is the one that goes on the part.

The model: FLASH_KEYR unlocks FLASH_CR with the two keys (a wrong key locks it until reset);
with PER set, setting STRT erases the page PNB; with PG set, two word writes to an aligned
double word of the drive region program it, if it is erased (or the data is zero). A
write while locked or without PG, of another size, out of order, to a programmed double
word, or a page outside the region sets the part's flag in FLASH_SR (WRPERR, PGSERR,
SIZERR, PGAERR, PROGERR) and changes nothing; EOP only with EOPIE. FLASH_OPTR reads as
provisioned (single bank) unless given. Not modelled: BSY is never seen set (operations
finish at once), no ECC (a double word half-programmed by a power cut reads back as its
bits; the part may raise an uncorrectable-ECC NMI there: docs/firmware.md), no caches.
A power cut (``Flash.power_cut_after``) stops the CPU at the byte where it
happens: the emulator stops there, and nothing after it runs.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from typing import Any

from unicorn import UC_ARCH_ARM, UC_HOOK_MEM_WRITE, UC_MODE_MCLASS, UC_MODE_THUMB, Uc
from unicorn import arm_const as arm

from firmware.boot import BOOT_STATUS, SLOT_REFUSALS
from firmware.build import artefact
from firmware.cortex_m4 import (
    ARGUMENT_AREA,
    STACK_PAINT,
    ElfInfo,
    EmulationError,
    InstructionCounter,
    call_function,
)
from firmware_sim.flash import FLASH_SIZE, SECTOR_SIZE, WRITE_UNIT, Flash, PowerLoss

FLASH_REGISTERS = 0x4002_2000
FLASH_KEYR, FLASH_SR, FLASH_CR, FLASH_OPTR = 0x08, 0x10, 0x14, 0x20
FLASH_KEYS = (0x4567_0123, 0xCDEF_89AB)
SR_EOP, SR_PROGERR, SR_WRPERR, SR_PGAERR, SR_SIZERR, SR_PGSERR = (1 << 0, 1 << 3, 1 << 4,
                                                                  1 << 5, 1 << 6, 1 << 7)
CR_PG, CR_PER, CR_STRT, CR_EOPIE, CR_LOCK = 1 << 0, 1 << 1, 1 << 16, 1 << 24, 1 << 31
OPTR_DBANK = 1 << 22
OPTR_SINGLE_BANK = 0xFFAF_F8AA
"""FLASH_OPTR as the drive's provisioning leaves it: ST's factory value with DBANK cleared."""
CR_PNB_SHIFT, CR_PNB_MASK = 3, 0x7F << 3
FLASH_BASE = 0x0800_0000
PAGE_SIZE = 4096
BOOT_MAX_INSTRUCTIONS = 20_000_000
"""A boot (two slot hashes, a parse, record writes) that has not returned by then hangs."""
REQUEST_MAX_INSTRUCTIONS = 60_000_000
"""A service request (the slot check verifies a signature: 25 M) that has not returned."""


class FlashController:
    """The FLASH peripheral's registers and the drive region behind them."""

    def __init__(self, flash: Flash, region: int, optr: int = OPTR_SINGLE_BANK) -> None:
        self.flash = flash
        self.region = region
        self.optr = optr
        self.first_page = (region - FLASH_BASE) // PAGE_SIZE
        self.cr = CR_LOCK
        self.sr = 0
        self._keys_seen = 0
        self._locked_until_reset = False
        self._pending: dict[int, int] = {}
        self.power_lost = False

    # -- registers --
    def read_register(self, uc: Uc, offset: int, size: int, _user: Any) -> int:
        return {FLASH_SR: self.sr, FLASH_CR: self.cr, FLASH_OPTR: self.optr}.get(offset, 0)

    def write_register(self, uc: Uc, offset: int, size: int, value: int, _user: Any) -> None:
        if offset == FLASH_KEYR:
            self._unlock_step(value)
        elif offset == FLASH_SR:
            self.sr &= ~value  # write 1 to clear
        elif offset == FLASH_CR:
            self._write_cr(uc, value)

    def _unlock_step(self, value: int) -> None:
        if not self.cr & CR_LOCK or self._locked_until_reset:
            return
        if value != FLASH_KEYS[self._keys_seen]:
            self._locked_until_reset = True  # a wrong key, or keys out of order (RM0440)
            return
        self._keys_seen += 1
        if self._keys_seen == len(FLASH_KEYS):
            self.cr &= ~CR_LOCK
            self._keys_seen = 0

    def _write_cr(self, uc: Uc, value: int) -> None:
        if self.cr & CR_LOCK:
            return
        self.cr = value & ~CR_STRT
        if value & CR_STRT and value & CR_PER:
            page = ((value & CR_PNB_MASK) >> CR_PNB_SHIFT) - self.first_page
            if not 0 <= page < FLASH_SIZE // SECTOR_SIZE:
                self.sr |= SR_WRPERR  # the program's own pages are write-protected here
                return
            self._do(uc, lambda: self.flash.erase_sector(page))
        if not value & CR_PG:
            self._pending.clear()

    # -- the drive region --
    def read_region(self, uc: Uc, offset: int, size: int, _user: Any) -> int:
        return int.from_bytes(self.flash.data[offset:offset + size], "little")

    def write_region(self, uc: Uc, offset: int, size: int, value: int, _user: Any) -> None:
        if self.cr & CR_LOCK:
            self.sr |= SR_WRPERR
            return
        if not self.cr & CR_PG:
            self.sr |= SR_PGSERR
            return
        unit = offset - offset % WRITE_UNIT
        if size != 4:
            self.sr |= SR_SIZERR
            self._pending.clear()
            return
        if offset % 4 or (offset != unit and unit not in self._pending):
            self.sr |= SR_PGAERR  # a double word is two aligned words, the first first
            self._pending.clear()
            return
        if offset == unit:
            self._pending = {unit: value}
            return
        data = self._pending.pop(unit).to_bytes(4, "little") + value.to_bytes(4, "little")
        erased = self.flash.data[unit:unit + WRITE_UNIT] == b"\xff" * WRITE_UNIT
        if not erased and data != bytes(WRITE_UNIT):
            self.sr |= SR_PROGERR  # the part programs only an erased double word (or zeros)
            return
        self._do(uc, lambda: self.flash.program(unit, data))

    def _do(self, uc: Uc, operation: Any) -> None:
        try:
            operation()
            if self.cr & CR_EOPIE:
                self.sr |= SR_EOP
        except PowerLoss:
            self.power_lost = True
            uc.emu_stop()


RCC_REGISTERS = 0x4002_1000
RCC_CRRCR, CRRCR_HSI48ON, CRRCR_HSI48RDY = 0x98, 1 << 0, 1 << 1
RNG_PAGE, RNG_OFFSET = 0x5006_0000, 0x800
RNG_CR, RNG_SR, RNG_DR = 0x00, 0x04, 0x08
RNG_CR_RNGEN, RNG_SR_DRDY, RNG_SR_SECS, RNG_SR_SEIS = 1 << 2, 1 << 0, 1 << 2, 1 << 6
SCRATCH_ADDRESS = 0x6000_0000
"""Where a request is put for the services (the bytes ISO-TP would have reassembled): the
external-RAM region, apart from the program's RAM."""
SCRATCH_BYTES = 1 << 16


class ClockAndRandom:
    """RCC (HSI48 becomes ready as soon as it is switched on; enable bits read back) and the
    RNG: with RNGEN set, DRDY is set and each read of DR gives the next four bytes of
    ``random_bytes`` (little-endian). ``fail_next`` makes the next read a seed error (SECS and
    SEIS set, DRDY clear), as the part reports one."""

    def __init__(self, random_bytes: Any) -> None:
        self.random_bytes = random_bytes
        self.rcc: dict[int, int] = {}
        self.rng_cr = 0
        self.rng_sr = 0
        self.fail_next = False

    def read_rcc(self, uc: Uc, offset: int, size: int, _user: Any) -> int:
        value = self.rcc.get(offset, 0)
        if offset == RCC_CRRCR and value & CRRCR_HSI48ON:
            value |= CRRCR_HSI48RDY
        return value

    def write_rcc(self, uc: Uc, offset: int, size: int, value: int, _user: Any) -> None:
        self.rcc[offset] = value

    def read_rng(self, uc: Uc, offset: int, size: int, _user: Any) -> int:
        offset -= RNG_OFFSET
        if offset == RNG_CR:
            return self.rng_cr
        if offset == RNG_SR:
            if self.fail_next:
                return RNG_SR_SECS | RNG_SR_SEIS
            return self.rng_sr | (RNG_SR_DRDY if self.rng_cr & RNG_CR_RNGEN else 0)
        if offset == RNG_DR and self.rng_cr & RNG_CR_RNGEN and not self.fail_next:
            return int.from_bytes(self.random_bytes(4), "little")
        return 0

    def write_rng(self, uc: Uc, offset: int, size: int, value: int, _user: Any) -> None:
        offset -= RNG_OFFSET
        if offset == RNG_CR:
            if self.rng_cr & RNG_CR_RNGEN and not value & RNG_CR_RNGEN:
                self.fail_next = False  # a restart clears the seed error
            self.rng_cr = value
        elif offset == RNG_SR:
            self.rng_sr &= value  # SEIS and CEIS are cleared by writing 0


@dataclass(frozen=True)
class G4BootResult:
    status: str
    """As firmware.boot.CBootResult's."""
    slot: int
    trial: bool
    refusals: tuple[str | None, str | None]
    instructions: int
    """What the boot took on the part's core."""


class EmulatedG4Board:
    """The STM32G474 drive build on the emulated part, its drive region on ``flash``."""

    def __init__(self, flash: Flash, count_instructions: bool = True,
                 optr: int = OPTR_SINGLE_BANK, random_bytes: Any = None) -> None:
        """``random_bytes(n)``: what the RNG gives (default: os.urandom)."""
        self.info = info = ElfInfo.read(artefact("stm32g4"))
        self.region = info.address("__drive_flash")
        if info.address("__drive_flash_size") != FLASH_SIZE:
            raise EmulationError("the linker script's drive region is not the flash layout's")
        self.stack_top = info.address("__stack_top")
        self.halt = info.address("fcpid_g4_halt")
        uc = self.uc = Uc(UC_ARCH_ARM, UC_MODE_THUMB | UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm.UC_CPU_ARM_CORTEX_M4)
        uc.mem_map(info.address("__flash_start"), info.address("__flash_size"))
        uc.mem_map(info.address("__ram_start"), info.address("__ram_size"))
        for address, data in info.segments:
            uc.mem_write(address, data)
        self.controller = FlashController(flash, self.region, optr)
        c = self.controller
        uc.mmio_map(self.region, FLASH_SIZE, c.read_region, None, c.write_region, None)
        uc.mmio_map(FLASH_REGISTERS, 0x400, c.read_register, None, c.write_register, None)
        self.clocks = k = ClockAndRandom(random_bytes or os.urandom)
        uc.mmio_map(RCC_REGISTERS, 0x400, k.read_rcc, None, k.write_rcc, None)
        uc.mmio_map(RNG_PAGE, 0x1000, k.read_rng, None, k.write_rng, None)
        uc.mem_map(SCRATCH_ADDRESS, SCRATCH_BYTES)
        self._counter = InstructionCounter(uc, info) if count_instructions else None
        self._call_sp = self.stack_top - ARGUMENT_AREA
        self.call("fcpid_g4_start")
        self._paint_from = (info.address("__bss_end") + 7) & ~7
        self.paint_stack()

    def paint_stack(self) -> None:
        """Fill the free stack with the paint byte: :meth:`stack_bytes` measures from here."""
        self.uc.mem_write(self._paint_from,
                          bytes([STACK_PAINT]) * (self._call_sp - self._paint_from))

    def stack_bytes(self) -> int:
        """The deepest stack the calls since the last painting have used."""
        painted = bytes(self.uc.mem_read(self._paint_from, self._call_sp - self._paint_from))
        return len(painted.lstrip(bytes([STACK_PAINT])))  # the paint left below the deepest

    @property
    def instructions(self) -> int:
        return self._counter.instructions if self._counter else 0

    def call(self, function: str, *args: int, stack: bytes = b"",
             max_instructions: int = BOOT_MAX_INSTRUCTIONS) -> int | None:
        """Run ``function`` (arguments as :func:`firmware.cortex_m4.call_function` takes
        them); None when the power was cut during it (the CPU stopped)."""
        try:
            return call_function(self.uc, self.info, self.halt, self._call_sp, function, args,
                                 stack, max_instructions)
        except EmulationError:
            if self.controller.power_lost:
                return None
            raise

    def boot(self, identity: tuple[int, int]) -> G4BootResult | None:
        """The bootloader's decision after a reset; None when the power was cut in it."""
        before = self.instructions
        status = self.call("fcpid_g4_boot", *identity)
        if status is None:
            return None
        raw = bytes(self.uc.mem_read(self.info.address("fcpid_g4_boot_result"), 16))
        refusals = struct.unpack_from("<ii", raw, 8)
        return G4BootResult(BOOT_STATUS[status], raw[4], bool(raw[5]),
                            (SLOT_REFUSALS[refusals[0]], SLOT_REFUSALS[refusals[1]]),
                            self.instructions - before)

    def watch_writes(self) -> list[tuple[int, int]]:
        """From now on, record every write the CPU makes outside its RAM and the registers and
        flash region it drives (a stray pointer); returns the list the hook fills."""
        ram, ram_end = self.info.address("__ram_start"), (self.info.address("__ram_start")
                                                           + self.info.address("__ram_size"))
        allowed = ((FLASH_REGISTERS, FLASH_REGISTERS + 0x400),
                   (RCC_REGISTERS, RCC_REGISTERS + 0x400), (RNG_PAGE, RNG_PAGE + 0x1000),
                   (self.region, self.region + FLASH_SIZE))
        strays: list[tuple[int, int]] = []

        def on_write(uc: Uc, access: int, address: int, size: int, value: int,
                     _user: Any) -> None:
            if not any(lo <= address < hi for lo, hi in allowed):
                strays.append((address, size))

        self.uc.hook_add(UC_HOOK_MEM_WRITE, on_write, begin=0, end=ram - 1)
        self.uc.hook_add(UC_HOOK_MEM_WRITE, on_write, begin=ram_end, end=0xFFFF_FFFF)
        return strays

    def start_services(self, identity: tuple[int, int]) -> None:
        """The UDS server after a boot that ran (:meth:`boot` gave "ok")."""
        self.call("fcpid_g4_services_start", *identity)

    def request(self, request: bytes, now_ns: int) -> bytes | None:
        """One service request to the drive's UDS server; its response (b"": suppressed), or
        None when the power was cut while it ran."""
        if len(request) > SCRATCH_BYTES:
            raise ValueError("a request larger than the scratch region")
        self.uc.mem_write(SCRATCH_ADDRESS, request)
        length = self.call("fcpid_g4_request", SCRATCH_ADDRESS, len(request),
                           now_ns & 0xFFFF_FFFF, (now_ns >> 32) & 0xFFFF_FFFF,
                           max_instructions=REQUEST_MAX_INSTRUCTIONS)
        if length is None:
            return None
        return bytes(self.uc.mem_read(self.info.address("fcpid_g4_response"), length))

    def _frames_sent(self) -> list[bytes]:
        """Take the frames the service link queued since the last call."""
        address = self.info.address
        count = int.from_bytes(self.uc.mem_read(address("fcpid_g4_tx_count"), 4), "little")
        lengths = bytes(self.uc.mem_read(address("fcpid_g4_tx_length"), count))
        data = bytes(self.uc.mem_read(address("fcpid_g4_tx_data"), 8 * count))
        self.uc.mem_write(address("fcpid_g4_tx_count"), bytes(4))
        return [data[8 * i:8 * i + lengths[i]] for i in range(count)]

    def service_frame(self, data: bytes, now_ns: int) -> list[bytes] | None:
        """One frame (at most 8 bytes) on the service request identifier; the frames the drive
        sent in answer, or None when the power was cut while it ran."""
        if len(data) > 8:
            raise ValueError("a CAN frame carries at most 8 bytes")
        self.uc.mem_write(SCRATCH_ADDRESS, data)
        done = self.call("fcpid_g4_service_frame", SCRATCH_ADDRESS, len(data),
                         now_ns & 0xFFFF_FFFF, (now_ns >> 32) & 0xFFFF_FFFF,
                         max_instructions=REQUEST_MAX_INSTRUCTIONS)
        return None if done is None else self._frames_sent()

    def service_poll(self, now_ns: int) -> list[bytes] | None:
        """The service timers at ``now_ns``; the frames they sent (None: power cut)."""
        done = self.call("fcpid_g4_service_poll", now_ns & 0xFFFF_FFFF,
                         (now_ns >> 32) & 0xFFFF_FFFF)
        return None if done is None else self._frames_sent()

    def _sent_with_ids(self) -> list[tuple[int, bytes]]:
        address = self.info.address
        count = int.from_bytes(self.uc.mem_read(address("fcpid_g4_tx_count"), 4), "little")
        ids = struct.unpack(f"<{count}I", bytes(self.uc.mem_read(address("fcpid_g4_tx_id"),
                                                                  4 * count)))
        return list(zip(ids, [f for f in self._frames_sent()], strict=True))

    def node_start(self) -> int:
        """Power on the node after :meth:`boot`; fcpid_node_init's status (0: running)."""
        status = self.call("fcpid_g4_node_start")
        if status is None:
            raise EmulationError("the power was cut while the node started")
        return status

    def node_frame(self, identifier: int, data: bytes, now_ns: int) -> list[tuple[int, bytes]]:
        """A received frame, as the CAN receive interrupt hands it over; the frames sent."""
        if len(data) > 8:
            raise ValueError("a CAN frame carries at most 8 bytes")
        self.uc.mem_write(SCRATCH_ADDRESS, data)
        done = self.call("fcpid_g4_node_frame", identifier, SCRATCH_ADDRESS, len(data), 0,
                         stack=struct.pack("<q", now_ns))
        if done is None:
            raise EmulationError("the power was cut in a frame")
        return self._sent_with_ids()

    def node_poll(self, now_ns: int) -> list[tuple[int, bytes]]:
        """The timer interrupt at ``now_ns``; the frames sent."""
        if self.call("fcpid_g4_node_poll", now_ns & 0xFFFF_FFFF,
                     (now_ns >> 32) & 0xFFFF_FFFF) is None:
            raise EmulationError("the power was cut in the timer")
        return self._sent_with_ids()

    def sizes(self) -> dict[str, int]:
        """Flash and RAM of the build, in bytes."""
        size = self.info.size
        return {"flash": size(".isr_vector") + size(".text") + size(".rodata") + size(".data"),
                "ram_static": size(".data") + size(".bss")}
