"""The sanitizer child: the UBSan build of the C core run on hostile inputs, in its own process.

    python -m firmware.fuzz < cases.json

UndefinedBehaviorSanitizer aborts the process at the first finding (signed overflow, a shift
out of range, a misaligned or null access, ...), so the tests run it here, in a child, and
read its verdicts. Zig ships no AddressSanitizer runtime; instead every input is placed right
against an inaccessible guard page, once ending at the page above it and once starting at the
page below it, so a read past either end of the buffer is a segmentation fault, not silence.

stdin: a JSON list of cases, each ``{"parse": HEX}`` (image bytes) or
``{"tick": HEX, "theta": INT, "inputs": [[gyro, mode, ref, pos_ref, base_rate], ...]}``
(``theta``: the integrated angle to start from, as a drive node sets it) or
``{"verify": [SIGNATURE, MESSAGE, PUBLIC_KEY]}`` (hex; Ed25519 by ``fcpid_ed25519_verify``).
stdout: one JSON line per case, written and flushed before the next starts (a crash names
its case by the count of lines): for ``parse`` the two statuses (end-aligned, start-aligned) of
``fcpid_image_parse`` and the two lengths ``fcpid_image_slot_length`` finds in the same
bytes taken as a slot, for ``tick`` the controller's fields after each tick, for ``verify``
the verdicts (1: valid) with the message against either guard page.
"""

from __future__ import annotations

import ctypes
import json
import mmap
import sys
from typing import Any

from firmware.build import artefact
from firmware.host import read_field_table

PAGE = mmap.PAGESIZE
PROT_NONE = 0
MAX_INPUT_BYTES = 1 << 16


class GuardedBuffer:
    """Read-write pages with an inaccessible page below and above."""

    def __init__(self, capacity: int) -> None:
        self.pages = -(-capacity // PAGE)
        self._map = mmap.mmap(-1, (self.pages + 2) * PAGE)
        self.base = ctypes.addressof(ctypes.c_char.from_buffer(self._map))
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        for page in (0, self.pages + 1):
            if libc.mprotect(self.base + page * PAGE, PAGE, PROT_NONE) != 0:
                raise OSError(ctypes.get_errno(), "mprotect failed")

    def at_end(self, data: bytes) -> int:
        """Place ``data`` ending at the upper guard page; returns its address."""
        start = (self.pages + 1) * PAGE - len(data)
        self._map[start:start + len(data)] = data
        return self.base + start

    def at_start(self, data: bytes) -> int:
        """Place ``data`` starting at the lower guard page; returns its address."""
        self._map[PAGE:PAGE + len(data)] = data
        return self.base + PAGE


def _bind(lib: ctypes.CDLL) -> None:
    p, i32, i64, u32 = ctypes.c_void_p, ctypes.c_int32, ctypes.c_int64, ctypes.c_uint32
    lib.fcpid_image_parse.argtypes = [p, u32, p]
    lib.fcpid_image_parse.restype = i32
    lib.fcpid_image_slot_length.argtypes = [p, u32]
    lib.fcpid_image_slot_length.restype = u32
    lib.fcpid_init.argtypes = [p, p]
    lib.fcpid_init.restype = None
    lib.fcpid_tick.argtypes = [p, i32, i32, i32, i64, i32]
    lib.fcpid_tick.restype = ctypes.c_int16
    lib.fcpid_ed25519_verify.argtypes = [p, p, ctypes.c_size_t, p]
    lib.fcpid_ed25519_verify.restype = i32


def run(cases: list[dict[str, Any]], out: Any) -> None:
    lib = ctypes.CDLL(str(artefact("host-ubsan")))
    _bind(lib)
    fields = read_field_table(lib, "controller")
    image = ctypes.create_string_buffer(ctypes.c_uint32.in_dll(lib, "fcpid_image_size").value)
    ctl = ctypes.create_string_buffer(ctypes.c_uint32.in_dll(lib, "fcpid_controller_size").value)
    buffer = GuardedBuffer(MAX_INPUT_BYTES)
    tick_buffer = GuardedBuffer(MAX_INPUT_BYTES)

    def value(name: str) -> int:
        offset, size, signed = fields[name]
        return int.from_bytes(ctl.raw[offset:offset + size], "little", signed=signed)

    for case in cases:
        if "parse" in case:
            data = bytes.fromhex(case["parse"])
            places = (buffer.at_end, buffer.at_start)
            result: Any = [lib.fcpid_image_parse(place(data), len(data), image)
                           for place in places]
            result += [lib.fcpid_image_slot_length(place(data), len(data)) for place in places]
        elif "verify" in case:
            signature, message, key = (bytes.fromhex(part) for part in case["verify"])
            result = [lib.fcpid_ed25519_verify(signature, place(message), len(message), key)
                      for place in (buffer.at_end, buffer.at_start)]
        else:
            data = bytes.fromhex(case["tick"])
            status = lib.fcpid_image_parse(tick_buffer.at_end(data), len(data), image)
            if status != 0:
                raise SystemExit(f"tick case image refused ({status})")
            lib.fcpid_init(ctl, image)
            offset, size, _ = fields["theta"]
            ctl[offset:offset + size] = case.get("theta", 0).to_bytes(size, "little", signed=True)
            result = []
            for gyro, mode, ref, pos_ref, base_rate in case["inputs"]:
                lib.fcpid_tick(ctl, gyro, mode, ref, pos_ref, base_rate)
                result.append({name: value(name) for name in fields})
        out.write(json.dumps(result) + "\n")
        out.flush()


def main() -> int:
    run(json.load(sys.stdin), sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
