"""The C core as a shared library for this machine: a drop-in engine for FcpidController.

:class:`HostController` is a ``ctypes`` structure laid out as the C ``fcpid_controller_t``
(the layout is read from the library's own field table, so it is the compiler's, not a copy),
so its telemetry and state attributes read the C struct directly. The tick is called through
``cffi`` (ABI mode: no compiler for CPython extensions needed): half the per-call cost of
``ctypes``, and it refuses integers that do not fit the C types instead of wrapping them.
:func:`run_ticks` replays many ticks per call (``fcpid_run``), for files.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Iterator
from typing import Any

import cffi
import numpy as np

from firmware import OBSERVER_STATE_FIELDS, observer_state_names, refusal
from firmware.build import BuildError, artefact
from firmware_sim.controller import FcpidController
from protocol.image import ControllerImage

_CTYPES = {(1, True): ctypes.c_int8, (1, False): ctypes.c_uint8, (2, True): ctypes.c_int16,
           (2, False): ctypes.c_uint16, (4, True): ctypes.c_int32, (4, False): ctypes.c_uint32,
           (8, True): ctypes.c_int64, (8, False): ctypes.c_uint64}
_CDEF = """
int16_t fcpid_tick(void *c, int32_t gyro_q31, int32_t mode, int32_t ref, int64_t pos_ref,
                   int32_t base_rate_q31);
int16_t fcpid_feedforward_q15(void *c, int32_t sign, int32_t speed_est_q31, int32_t static_ticks,
                              int32_t t_yh_q16);
"""


class _Field(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char_p), ("offset", ctypes.c_uint16), ("size", ctypes.c_uint8),
                ("is_signed", ctypes.c_uint8)]


def read_field_table(lib: ctypes.CDLL, struct: str) -> dict[str, tuple[int, int, bool]]:
    """{name: (offset, size, signed)} of a C field table (``fcpid_STRUCT_fields``)."""
    count = ctypes.c_uint32.in_dll(lib, f"fcpid_{struct}_field_count").value
    entries = (_Field * count).in_dll(lib, f"fcpid_{struct}_fields")
    return {e.name.decode(): (e.offset, e.size, bool(e.is_signed)) for e in entries}


def numpy_dtype(fields: dict[str, tuple[int, int, bool]], itemsize: int) -> np.dtype:
    """A structured dtype with the C struct's field offsets."""
    names = list(fields)
    return np.dtype({"names": names,
                     "formats": [f"<{'i' if fields[n][2] else 'u'}{fields[n][1]}" for n in names],
                     "offsets": [fields[n][0] for n in names], "itemsize": itemsize})


class HostController(ctypes.Structure):
    """FcpidController's interface on the C tick: ``tick``, ``reset``, ``telemetry``, ``state``,
    ``feedforward_q15``, the telemetry and state attributes (``theta`` writable), ``image``.

    Inputs must fit the C types of ``fcpid_tick`` (int32, and int64 for ``pos_ref``), as the
    conformance vectors state; anything else raises ValueError rather than wrapping."""

    TELEMETRY_FIELDS = FcpidController.TELEMETRY_FIELDS
    STATE_FIELDS = FcpidController.STATE_FIELDS

    def __new__(cls, *args: Any, **kwargs: Any) -> HostController:
        library()  # the struct's fields come from the library: bind them before allocating
        return super().__new__(cls)

    def __init__(self, image: ControllerImage) -> None:
        super().__init__()
        lib = library()
        self.image = image
        data = image._encoded or image.to_bytes()
        self._bytes = ctypes.create_string_buffer(data, len(data))  # the LUTs live here
        self._decoded = ctypes.create_string_buffer(_layout["image_size"])
        status = lib.fcpid_image_parse(self._bytes, len(data), self._decoded)
        if status != 0:
            raise refusal(status, "the C parser")
        lib.fcpid_init(self, self._decoded)
        self._observer_names = observer_state_names(image)
        self._self = _ffi.cast("void *", ctypes.addressof(self))
        self._tick = _calls.fcpid_tick

    def tick(self, gyro_q31: int, mode: int, ref: int, pos_ref: int = 0,
             base_rate_q31: int = 0) -> int:
        """One control period (see FcpidController.tick); returns the command (Q15)."""
        try:
            return self._tick(self._self, gyro_q31, mode, ref, pos_ref, base_rate_q31)
        except OverflowError as exc:
            raise ValueError(f"tick input outside its C type: {exc}") from None

    def reset(self) -> None:
        """Clear the loop state, not the integrated angle."""
        library().fcpid_reset(self)

    def feedforward_q15(self, sign: int, speed_est_q31: int, static_ticks: int | None,
                        t_yh_q16: int) -> int:
        """Friction feed-forward (signed Q15): see FcpidController.feedforward_q15."""
        if static_ticks is not None and static_ticks == 0 and t_yh_q16 == 0:
            raise ZeroDivisionError("static zone with t_yh = 0")  # as the Python reference
        ticks = -1 if static_ticks is None else static_ticks
        return _calls.fcpid_feedforward_q15(self._self, sign, speed_est_q31, ticks, t_yh_q16)

    def telemetry(self) -> dict[str, int]:
        """This tick's intermediate values, by TELEMETRY_FIELDS name."""
        return {name: int(getattr(self, name)) for name in self.TELEMETRY_FIELDS}

    def state(self) -> dict[str, int]:
        """The loop state carried to the next tick, by STATE_FIELDS name, then the observer's
        states ``obs_x0``, ... (none without the observer), as FcpidController.state()."""
        return {name: int(getattr(self, name))
                for name in self.STATE_FIELDS + self._observer_names}

    @property
    def obs_x(self) -> list[int]:
        """The observer's states (FcpidController.obs_x): as many as it runs."""
        return [int(getattr(self, name)) for name in self._observer_names]


_lib: ctypes.CDLL | None = None
_ffi = cffi.FFI()
_ffi.cdef(_CDEF)
_calls: Any = None
_layout: dict[str, Any] = {}


def library() -> ctypes.CDLL:
    """The host build, loaded once (built first if the cache has none)."""
    global _lib, _calls
    if _lib is None:
        path = str(artefact("host"))
        lib = ctypes.CDLL(path)
        _bind(lib)
        _calls = _ffi.dlopen(path)
        _lib = lib
    return _lib


def _bind(lib: ctypes.CDLL) -> None:
    ptr = ctypes.c_void_p
    i32, u32 = ctypes.c_int32, ctypes.c_uint32
    fields = read_field_table(lib, "controller")
    size = ctypes.c_uint32.in_dll(lib, "fcpid_controller_size").value
    struct_fields: list[tuple[str, Any]] = []
    at = 0
    for name, (offset, width, signed) in sorted(fields.items(), key=lambda kv: kv[1][0]):
        if offset > at:
            struct_fields.append((f"_pad{at}", ctypes.c_uint8 * (offset - at)))
        struct_fields.append((name, _CTYPES[width, signed]))
        at = offset + width
    if size > at:
        struct_fields.append((f"_pad{at}", ctypes.c_uint8 * (size - at)))
    HostController._fields_ = struct_fields
    if ctypes.sizeof(HostController) != size or any(
            getattr(HostController, n).offset != off for n, (off, _, _) in fields.items()):
        raise BuildError("the ctypes view of fcpid_controller_t does not match the library")
    missing = set(FcpidController.TELEMETRY_FIELDS + FcpidController.STATE_FIELDS
                  + OBSERVER_STATE_FIELDS) - set(fields)
    if missing:
        raise BuildError(f"fcpid_controller_t lacks {sorted(missing)}")
    ctl = ctypes.POINTER(HostController)
    lib.fcpid_image_parse.argtypes = [ctypes.c_char_p, u32, ptr]
    lib.fcpid_image_parse.restype = i32
    lib.fcpid_image_status_name.argtypes = [i32]
    lib.fcpid_image_status_name.restype = ctypes.c_char_p
    lib.fcpid_crc32.argtypes = [ctypes.c_char_p, u32]
    lib.fcpid_crc32.restype = u32
    lib.fcpid_crc32_continue.argtypes = [u32, ctypes.c_char_p, u32]
    lib.fcpid_crc32_continue.restype = u32
    lib.fcpid_image_crc32.argtypes = [ctypes.c_char_p, u32]
    lib.fcpid_image_crc32.restype = u32
    lib.fcpid_image_slot_length.argtypes = [ctypes.c_char_p, u32]
    lib.fcpid_image_slot_length.restype = u32
    lib.fcpid_presliding_step_q31.argtypes = [i32, i32, i32, i32, ctypes.c_char_p, u32]
    lib.fcpid_presliding_step_q31.restype = i32
    lib.fcpid_init.argtypes = [ctl, ptr]
    lib.fcpid_init.restype = None
    lib.fcpid_reset.argtypes = [ctl]
    lib.fcpid_reset.restype = None
    lib.fcpid_run.argtypes = [ctl, ptr, u32, ptr]
    lib.fcpid_run.restype = None
    inputs = read_field_table(lib, "tick_input")
    _layout.update(
        image_size=ctypes.c_uint32.in_dll(lib, "fcpid_image_size").value,
        image_fields=read_field_table(lib, "image"),
        controller=numpy_dtype(fields, size),
        inputs=numpy_dtype(inputs, ctypes.c_uint32.in_dll(lib, "fcpid_tick_input_size").value))


IMAGE_POINTER_FIELDS = ("key_hash", "signature", "presliding_shape")
"""The entries of ``fcpid_image_fields`` that are addresses into the image bytes."""


def parse_in_c(data: bytes) -> tuple[str, dict[str, int]]:
    """The host C parser's verdict on ``data``: the refusal code (``ImageError.code``, "ok"),
    and when ok what it decoded beside the parameters (``fcpid_image_fields``: lengths, the
    security counter, the flags, the image CRC), the pointers as offsets into ``data`` (-1 for
    NULL)."""
    lib = library()
    buffer = ctypes.create_string_buffer(data, len(data))
    decoded = ctypes.create_string_buffer(_layout["image_size"])
    status = lib.fcpid_image_parse(buffer, len(data), decoded)
    code = lib.fcpid_image_status_name(status).decode()
    if code != "ok":
        return code, {}
    base = ctypes.addressof(buffer)
    fields = {}
    for name, (offset, size, signed) in _layout["image_fields"].items():
        value = int.from_bytes(decoded.raw[offset:offset + size], sys.byteorder, signed=signed)
        if name in IMAGE_POINTER_FIELDS:
            value = value - base if value else -1
        fields[name] = value
    return code, fields


def input_dtype() -> np.dtype:
    """numpy dtype of ``fcpid_tick_input_t`` (fields pos_ref, gyro_q31, mode, ref,
    base_rate_q31)."""
    library()
    return _layout["inputs"]


REPLAY_CHUNK_TICKS = 4096
"""Ticks per C call when replaying: the snapshot buffer (~100 bytes a tick) is reused, so its
pages are touched once, not once per tick of a long file."""


def run_ticks(controller: HostController, inputs: np.ndarray,
              chunk: int = REPLAY_CHUNK_TICKS) -> Iterator[np.ndarray]:
    """Run every row of ``inputs`` (dtype :func:`input_dtype`) through ``controller``,
    ``chunk`` ticks per C call; yields, per call, the controller struct after each of its ticks
    (fields by name). Each yielded array is overwritten by the next call: copy to keep it."""
    lib = library()
    inputs = np.ascontiguousarray(inputs, dtype=_layout["inputs"])
    after = np.zeros(min(chunk, len(inputs)), dtype=_layout["controller"])
    for start in range(0, len(inputs), chunk):
        block = inputs[start:start + chunk]
        lib.fcpid_run(controller, block.ctypes.data, len(block), after.ctypes.data)
        yield after[:len(block)]
