"""The C drive's sequencer and base-rate estimate (``src/fcpid_sequencer.c``) from Python, on
the host test board's library, so tests hold them to ``firmware_sim.drive.sequencer`` and
``firmware_sim.sensing`` step by step (the co-simulation's C period runs the same code)."""

from __future__ import annotations

import ctypes

from firmware.boot import library


class CStep(ctypes.Structure):
    _fields_ = [(name, ctypes.c_int32) for name in ("mode", "duration_ticks", "start", "end",
                                                     "stop_on_motion")]


class CSequencer(ctypes.Structure):
    _fields_ = [("steps", ctypes.POINTER(CStep)), ("step_count", ctypes.c_int32),
                ("index", ctypes.c_int32), ("k", ctypes.c_int32), ("state", ctypes.c_int32),
                ("ticks_run", ctypes.c_uint32), ("pos_ref", ctypes.c_int64),
                ("first_tick", ctypes.c_uint32), ("armed_sync_tick", ctypes.c_int32)]


class CBaseRate(ctypes.Structure):
    _fields_ = [("has_last_count", ctypes.c_int32), ("last_count", ctypes.c_int32),
                ("filtered_q31", ctypes.c_int32), ("low_pass", ctypes.c_int32),
                ("deadband_q31", ctypes.c_int64), ("k_q24", ctypes.c_int64)]


def _bind() -> ctypes.CDLL:
    lib = library()
    lib.fcpid_sequencer_next.argtypes = [ctypes.POINTER(CSequencer), ctypes.c_int32,
                                         ctypes.c_int32, ctypes.POINTER(ctypes.c_int32),
                                         ctypes.POINTER(ctypes.c_int32)]
    lib.fcpid_sequencer_next.restype = None
    lib.fcpid_base_rate_update.argtypes = [ctypes.POINTER(CBaseRate), ctypes.c_int32,
                                           ctypes.c_int32]
    lib.fcpid_base_rate_update.restype = ctypes.c_int32
    lib.fcpid_ramp_value.argtypes = [ctypes.c_int32] * 4
    lib.fcpid_ramp_value.restype = ctypes.c_int32
    return lib


def sequencer_next(seq: CSequencer, speed_q31: int, threshold_q31: int) -> tuple[int, int]:
    """(mode, ref) of ``fcpid_sequencer_next``; ``seq`` advances."""
    mode, ref = ctypes.c_int32(), ctypes.c_int32()
    _bind().fcpid_sequencer_next(ctypes.byref(seq), speed_q31, threshold_q31,
                                 ctypes.byref(mode), ctypes.byref(ref))
    return mode.value, ref.value


def base_rate_update(estimator: CBaseRate, gyro_q31: int, encoder_low16: int) -> int:
    return _bind().fcpid_base_rate_update(ctypes.byref(estimator), gyro_q31, encoder_low16)


def ramp_value(start: int, end: int, k: int, duration: int) -> int:
    return _bind().fcpid_ramp_value(start, end, k, duration)
