"""The C drive's UDS server (``src/fcpid_uds.c``) on the host test board, from Python, with
``handle`` and ``poll`` as ``firmware_sim.drive.services.UdsServer`` has them, so a test gives
the C and the Python server the same requests, clock, seeds and flash and compares their
responses and flash writes. The board's flash is :class:`firmware.boot.HostBootloader`'s."""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from dataclasses import dataclass

from firmware.boot import harness_board, library

_RANDOM = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_uint8), ctypes.c_uint32)
RESPONSE_BYTES = 4095


@dataclass(frozen=True)
class DriveFacts:
    """What the services read of the drive (services.py's DriveServicesHost, in part)."""

    state: int
    boot_slot: int
    trial: bool
    has_flash: bool
    identity: tuple[int, int]
    running_security_counter: int


@dataclass(frozen=True)
class ServerStatus:
    rejected_service: int
    announcements: int
    pending_reset: bool
    session: int
    unlocked: bool


class CUdsServer:
    """The C server (one per process: the host board's). ``random_bytes(n)`` gives the seeds;
    the provisioning is read from the board's flash when the server is made."""

    def __init__(self, facts: DriveFacts, random_bytes: Callable[[int], bytes]) -> None:
        lib = self._lib = library()
        lib.fcpid_host_uds_setup.argtypes = [ctypes.c_uint32] * 7 + [_RANDOM]
        lib.fcpid_host_uds_setup.restype = None
        lib.fcpid_host_uds_handle.argtypes = [ctypes.c_char_p, ctypes.c_uint32, ctypes.c_int64,
                                              ctypes.c_char_p]
        lib.fcpid_host_uds_handle.restype = ctypes.c_uint32
        lib.fcpid_host_uds_poll.argtypes = [ctypes.c_int64]
        lib.fcpid_host_uds_poll.restype = None

        def fill(out: ctypes.Array, length: int) -> None:
            data = random_bytes(length)
            ctypes.memmove(out, data, length)

        self._random = _RANDOM(fill)
        with harness_board():
            lib.fcpid_host_uds_setup(facts.state, facts.boot_slot, int(facts.trial),
                                     int(facts.has_flash), facts.identity[0], facts.identity[1],
                                     facts.running_security_counter, self._random)
        self._response = ctypes.create_string_buffer(RESPONSE_BYTES)

    def settings(self, serial_number: str, firmware_version: str, node_id: int,
                 encoder_counts_per_rev: int, watchdog_ticks: int, telemetry_divider: int,
                 telemetry_mask: int, motion_threshold_q31: int) -> None:
        """The node's facts the data identifiers read."""
        self._strings = (serial_number.encode(), firmware_version.encode())  # kept alive
        self._lib.fcpid_host_uds_settings.argtypes = [ctypes.c_char_p, ctypes.c_char_p,
                                                      *[ctypes.c_uint32] * 5, ctypes.c_int32]
        self._lib.fcpid_host_uds_settings(*self._strings, node_id, encoder_counts_per_rev,
                                          watchdog_ticks, telemetry_divider, telemetry_mask,
                                          motion_threshold_q31)

    def counters(self, received: int, rejected_length: int, rejected_id: int, ticks: int,
                 missed_sensor: int, missed_sync: int,
                 faults: list[tuple[int, int]]) -> None:
        """The node's counts and fault log ((code, tick) pairs, oldest first)."""
        counts = (ctypes.c_uint32 * 6)(received, rejected_length, rejected_id, ticks,
                                       missed_sensor, missed_sync)
        codes = (ctypes.c_uint32 * max(len(faults), 1))(*[code for code, _ in faults])
        ticks_ = (ctypes.c_uint32 * max(len(faults), 1))(*[tick for _, tick in faults])
        self._lib.fcpid_host_uds_counters(counts, len(faults), codes, ticks_)

    def motion(self, state: int, theta: int, ticks: int, sync_tick: int) -> None:
        """The node's state the sequencer's routines read."""
        self._lib.fcpid_host_uds_motion.argtypes = [ctypes.c_uint32, ctypes.c_int64,
                                                    ctypes.c_uint32, ctypes.c_uint32]
        self._lib.fcpid_host_uds_motion(state, theta, ticks, sync_tick)

    def sequencer(self) -> dict[str, int]:
        """The sequencer's state, the image changes made and the settings, as the C drive
        holds them."""
        out = (ctypes.c_int64 * 12)()
        self._lib.fcpid_host_uds_sequencer(out)
        names = ("state", "index", "k", "ticks_run", "step_count", "first_tick",
                 "armed_sync_tick", "pos_ref", "image_changes", "watchdog_ticks",
                 "telemetry", "motion_threshold_q31")
        return dict(zip(names, out, strict=True))

    def handle(self, request: bytes, now_ns: int) -> bytes:
        with harness_board():
            length = self._lib.fcpid_host_uds_handle(request, len(request), now_ns,
                                                     self._response)
        return self._response.raw[:length]

    def poll(self, now_ns: int) -> None:
        with harness_board():
            self._lib.fcpid_host_uds_poll(now_ns)

    @property
    def status(self) -> ServerStatus:
        out = (ctypes.c_uint32 * 5)()
        self._lib.fcpid_host_uds_status(out)
        return ServerStatus(out[0], out[1], bool(out[2]), out[3], bool(out[4]))
