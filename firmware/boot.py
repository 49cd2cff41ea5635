"""The C bootloader (``src/fcpid_boot.c``) on the host test board, called from Python: its
flash region is loaded from and read back as the bytes of a ``firmware_sim.flash.Flash``, so
a test gives the C and the Python boot the same flash and compares what each decides and
writes, power cuts included."""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from firmware.build import artefact
from firmware_sim.flash import FLASH_SIZE

BOOT_STATUS = {0: "ok", 1: "no record", 2: "legacy record", 3: "no image", 4: "flash failed",
               5: "sequence exhausted"}
"""fcpid_boot's outcomes (``FCPID_BOOT_*`` of include/fcpid_boot.h)."""
SLOT_REFUSALS = {-1: None, 0: None, 1: "truncated", 2: "crc", 3: "magic", 4: "version",
                 5: "layout", 6: "value", 16: "not verified", 17: "wrong target",
                 18: "below security floor"}
"""A slot's verdict number -> the Python boot rule's SlotRefusal.code (None: it passes, or
was not examined)."""


class _Result(ctypes.Structure):
    _fields_ = [("status", ctypes.c_int32), ("slot", ctypes.c_uint8), ("trial", ctypes.c_uint8),
                ("refusal", ctypes.c_int32 * 2)]


@dataclass(frozen=True)
class CBootResult:
    status: str
    """"ok", "no record", "legacy record", "no image", "flash failed" or "sequence
    exhausted"."""
    slot: int
    trial: bool
    refusals: tuple[str | None, str | None]
    """Why each slot may not run (SlotRefusal.code), None where it passes or was not
    examined."""


HARNESS_BOARD = 0
"""The host board the test harnesses use (the C nodes of firmware.node take the others)."""
BOARD_LOCK = threading.RLock()
"""Held from selecting a host board to the end of the calls on it: the simulation's thread
and a harness may both reach the library (ctypes releases the GIL during a call)."""


@contextmanager
def harness_board() -> Iterator[ctypes.CDLL]:
    """The library with the harness's board selected, the board lock held."""
    with BOARD_LOCK:
        lib = library()
        lib.fcpid_host_board_select(HARNESS_BOARD)
        yield lib
_lib: ctypes.CDLL | None = None
_IMAGE_BYTES = 4096
"""Room for the C ``fcpid_image_t`` the boot decodes into (its size is a few hundred bytes)."""


def library() -> ctypes.CDLL:
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(artefact("drive-host")))
        lib.fcpid_host_board_flash.restype = ctypes.POINTER(ctypes.c_uint8 * FLASH_SIZE)
        lib.fcpid_host_board_power_cut_after.argtypes = [ctypes.c_int64]
        lib.fcpid_boot.argtypes = [ctypes.c_uint16, ctypes.c_uint8, ctypes.c_int32,
                                   ctypes.c_void_p, ctypes.POINTER(_Result)]
        lib.fcpid_boot.restype = None
        for name in ("fcpid_boot_confirm", "fcpid_boot_arm_trial", "fcpid_boot_erase_slot",
                     "fcpid_boot_forget_slot"):
            getattr(lib, name).restype = ctypes.c_int32
        lib.fcpid_boot_confirm.argtypes = [ctypes.c_uint32, ctypes.c_int32]
        lib.fcpid_boot_arm_trial.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_char_p]
        lib.fcpid_boot_erase_slot.argtypes = [ctypes.c_uint8, ctypes.c_uint8]
        lib.fcpid_boot_forget_slot.argtypes = [ctypes.c_uint8, ctypes.c_uint8]
        _lib = lib
    return _lib


class HostBootloader:
    """The C bootloader's functions on the host board's flash (one per process: the board's
    flash is the library's)."""

    def __init__(self, flash: bytes) -> None:
        self.load(flash)

    def load(self, flash: bytes) -> None:
        if len(flash) != FLASH_SIZE:
            raise ValueError(f"a flash region is {FLASH_SIZE} bytes, not {len(flash)}")
        with harness_board() as lib:
            ctypes.memmove(lib.fcpid_host_board_flash(), flash, FLASH_SIZE)
            lib.fcpid_host_board_power_cut_after(-1)

    @property
    def flash(self) -> bytes:
        with harness_board() as lib:
            return bytes(lib.fcpid_host_board_flash().contents)

    def power_cut_after(self, nbytes: int | None) -> None:
        """Cut the power once ``nbytes`` more bytes have been erased or programmed."""
        with harness_board() as lib:
            lib.fcpid_host_board_power_cut_after(-1 if nbytes is None else nbytes)

    @property
    def power_lost(self) -> bool:
        with harness_board() as lib:
            return bool(lib.fcpid_host_board_power_lost())

    def boot(self, identity: tuple[int, int], allow_lower_counter: bool = False) -> CBootResult:
        result = _Result()
        image = ctypes.create_string_buffer(_IMAGE_BYTES)
        with harness_board() as lib:
            lib.fcpid_boot(identity[0], identity[1], int(allow_lower_counter), image,
                           ctypes.byref(result))
        return CBootResult(BOOT_STATUS[result.status], result.slot, bool(result.trial),
                           (SLOT_REFUSALS[result.refusal[0]], SLOT_REFUSALS[result.refusal[1]]))

    def confirm(self, security_counter: int, allow_lower_counter: bool = False) -> int:
        with harness_board():
            return library().fcpid_boot_confirm(security_counter, int(allow_lower_counter))

    def arm_trial(self, new_slot: int, running_slot: int, digest: bytes) -> int:
        with harness_board():
            return library().fcpid_boot_arm_trial(new_slot, running_slot, digest)

    def erase_slot(self, slot: int, running_slot: int) -> int:
        with harness_board():
            return library().fcpid_boot_erase_slot(slot, running_slot)
