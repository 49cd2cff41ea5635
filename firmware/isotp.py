"""The C drive's ISO-TP link (``src/fcpid_isotp.c``) from Python, with the interface of
``protocol.isotp.IsoTpEndpoint`` (its reference model), so a test drives both with the same
frames and clock and compares what each sends, delivers and counts."""

from __future__ import annotations

import ctypes
from collections.abc import Callable

from firmware.boot import library

_TRANSMIT = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8),
                             ctypes.c_uint32)
CAN_BYTES = 8


def _bind() -> ctypes.CDLL:
    lib = library()
    if not hasattr(lib, "_isotp_bound"):
        lib.fcpid_isotp_init.argtypes = [ctypes.c_void_p, _TRANSMIT, ctypes.c_void_p,
                                         ctypes.c_uint32]
        lib.fcpid_isotp_init.restype = None
        lib.fcpid_isotp_on_frame.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_uint32,
                                             ctypes.c_int64]
        lib.fcpid_isotp_on_frame.restype = ctypes.c_uint32
        lib.fcpid_isotp_send.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_uint32,
                                         ctypes.c_int64]
        lib.fcpid_isotp_send.restype = None
        lib.fcpid_isotp_poll.argtypes = [ctypes.c_void_p, ctypes.c_int64]
        lib.fcpid_isotp_poll.restype = None
        lib.fcpid_isotp_message.argtypes = [ctypes.c_void_p]
        lib.fcpid_isotp_message.restype = ctypes.c_void_p
        for name in ("fcpid_isotp_errors", "fcpid_isotp_busy"):
            getattr(lib, name).argtypes = [ctypes.c_void_p]
            getattr(lib, name).restype = ctypes.c_uint32
        lib._isotp_bound = True
    return lib


class CIsoTpEndpoint:
    """One C ISO-TP link; ``transmit`` gets each frame it sends."""

    def __init__(self, transmit: Callable[[bytes], None], max_payload: int = 4095) -> None:
        lib = self._lib = _bind()
        size = ctypes.c_uint32.in_dll(lib, "fcpid_isotp_size").value
        self._link = ctypes.create_string_buffer(size)
        self._callback = _TRANSMIT(lambda _ctx, data, length: transmit(
            bytes(data[:min(length, CAN_BYTES)])))
        lib.fcpid_isotp_init(self._link, self._callback, None, max_payload)

    @property
    def errors(self) -> int:
        return self._lib.fcpid_isotp_errors(self._link)

    @property
    def busy(self) -> bool:
        return bool(self._lib.fcpid_isotp_busy(self._link))

    def on_frame(self, data: bytes, now_ns: int) -> bytes | None:
        length = self._lib.fcpid_isotp_on_frame(self._link, data, len(data), now_ns)
        if not length:
            return None
        return ctypes.string_at(self._lib.fcpid_isotp_message(self._link), length)

    def send(self, payload: bytes, now_ns: int) -> None:
        self._lib.fcpid_isotp_send(self._link, payload, len(payload), now_ns)

    def poll(self, now_ns: int) -> None:
        self._lib.fcpid_isotp_poll(self._link, now_ns)
