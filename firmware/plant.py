"""The emulated axis with its integration in C (``firmware/sim/fcpid_plant.c``), the
co-simulation's fast plant engine.

:class:`CAxisPlant` is a :class:`firmware_sim.platform.plant.AxisPlant` whose integrated state
(time, bristle, contact age, angles, speeds, torque, gyro filter, friction) lives in the C
struct and whose :meth:`~CAxisPlant.advance` runs the sub-steps in C: the same operations in
the same order, without FMA contraction, calling the same libm as CPython's ``math``, so every
result is the Python plant's bit for bit (tests/firmware/test_plant.py). What runs once a
period (the torque command's quantisation, the gyro's noise, quantum and delay, the encoder)
stays the Python plant's own code, on the C state.

The library is built at first use like the C tick (:mod:`firmware.build`, the ``c`` extra).
"""

from __future__ import annotations

import ctypes
import time
from operator import attrgetter
from typing import TYPE_CHECKING, Any

import cffi
import numpy as np

from firmware.build import FIRMWARE_DIR, artefact
from firmware.host import library as tick_library
from firmware_sim.cosim import TRACE_COLUMNS, Trace
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from protocol.frames import SequencerState
from protocol.scaling import Q15_FRAC_BITS, Q31_FRAC_BITS

if TYPE_CHECKING:
    from firmware_sim.cosim import CoSimulation
    from firmware_sim.drive.sequencer import Sequencer

HEADER = FIRMWARE_DIR / "sim" / "fcpid_plant.h"
SEQUENCER_HEADER = FIRMWARE_DIR / "include" / "fcpid_sequencer.h"
"""Declared before the plant's: its structs are part of the co-simulation's."""


def _declarations(header: str) -> str:
    """The header as cffi takes it: its declarations and integer ``#define`` constants, the
    include guard and includes left out (the struct is declared once, in C)."""
    kept = []
    for line in header.splitlines():
        words = line.split()
        if words and words[0].startswith("#") and not (words[0] == "#define" and len(words) == 3):
            continue
        kept.append(line)
    return "\n".join(kept)


STATE_FIELDS = ("t", "z", "age_s", "theta_m", "w_m", "theta_l", "w_l", "torque_nm",
                "torque_cmd_nm", "gyro_state", "friction_nm", "friction_impulse_nms")
"""The plant's integrated state, SI units: what the C struct holds and the Python plant's
attributes of the same names read and write."""
MAX_SUB_STEPS_PER_CALL = (1 << 31) - 1
"""The most sub-steps one C call runs (its count is an int32); the state carries over from
call to call, so more run as several calls with the same results."""

_ffi = cffi.FFI()
_ffi.cdef(_declarations(SEQUENCER_HEADER.read_text(encoding="utf-8"))
          + _declarations(HEADER.read_text(encoding="utf-8")))
_advance: Any = None


def advance_function() -> Any:
    """``fcpid_plant_advance`` of the plant library, built and loaded at first use
    (BuildError without the compiler). Called through ``ctypes.PyDLL``, which keeps the GIL:
    the call is well under a microsecond, and cffi's release and re-acquisition of the GIL
    around it hands the interpreter to the embedded host's threads twice a period, each time
    for up to the switch interval, which in the embedded emulator costs more than the plant
    itself (the struct is still cffi's: its fields read fastest from Python)."""
    global _advance
    if _advance is None:
        function = ctypes.PyDLL(str(artefact("plant"))).fcpid_plant_advance
        function.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_double, ctypes.c_double,
                             ctypes.c_double]
        function.restype = None
        _advance = function
    return _advance


_lib: Any = None


def library() -> Any:
    """The plant library through cffi (the header's constants, and the co-simulation's
    batched periods: one call each)."""
    global _lib
    if _lib is None:
        _lib = _ffi.dlopen(str(artefact("plant")))
    return _lib


def base_kind(kind: str) -> int:
    """The C code's number of a base motion (``FCPID_BASE_NONE`` for ``"none"``, ...)."""
    return int(getattr(library(), f"FCPID_BASE_{kind.upper()}"))


def _state(name: str) -> property:
    # read through attrgetter (no Python frame): the co-simulation reads the state each tick
    return property(attrgetter(f"_c.{name}"),
                    lambda self, value: setattr(self._c, name, value),
                    doc=f"``{name}`` of the C struct")


class CAxisPlant(AxisPlant):
    """:class:`AxisPlant` with its state in C and its sub-steps run there (bit-exact)."""

    def __init__(self, cfg: PlatformConfig, period_s: float) -> None:
        self._c = _ffi.new("fcpid_plant_t *")  # before AxisPlant's reset() writes the state
        self._address = int(_ffi.cast("uintptr_t", self._c))
        self._advance = advance_function()
        super().__init__(cfg, period_s)
        c = self._c
        c.rigid, c.memory = int(self.rigid), int(self.memory)
        c.j_m, c.j_l, c.k_s, c.c_s = self.j_m, self.j_l, self.k_s, self.c_s
        c.sigma0, c.sigma1 = self.sigma0, self.sigma1
        c.elastic_fraction = self.elastic_fraction
        for direction, friction, slip in ((c.cw, self.friction_cw, self.slip_cw),
                                          (c.ccw, self.friction_ccw, self.slip_ccw)):
            direction.f_k, direction.d_f, direction.w_s, direction.m_v = friction
            direction.slip = slip
        c.age_cap_s, c.ripple, c.ripple_n = self.age_cap_s, self.ripple, self.ripple_n
        base = self.base
        c.base_kind = base_kind(base.kind)
        c.base_amplitude, c.base_omega = base.amplitude, base.omega
        self._base_arrays = (_ffi.new("double[]", base.times), _ffi.new("double[]", base.angles))
        c.base_times, c.base_angles = self._base_arrays
        c.base_count = len(base.times)

    def advance(self, duration_s: float) -> None:
        """Integrate the axis over ``duration_s`` with the current torque command held."""
        if duration_s <= 0.0:
            return
        n, h, motor_a, gyro_a = self._coefficients(duration_s)
        while n > 0:  # the C count is an int32 (ctypes would wrap a larger one silently)
            chunk = min(n, MAX_SUB_STEPS_PER_CALL)
            self._advance(self._address, chunk, h, motor_a, gyro_a)
            n -= chunk

    def run_sequence(self, sim: CoSimulation, seq: Sequencer, threshold_q31: int, ticks: int,
                     record: bool = True) -> Trace | None:
        """``sim.run`` on ``seq`` (:meth:`firmware_sim.cosim.CoSimulation.run_sequence`) with
        every period in C (``fcpid_cosim_run``): the Python loop's steps in its order, the
        trace and every state after it (the plant's, the gyro's noise generator and delay
        line, the base-rate estimator's, the sequencer's, the tick's) the same bit for bit.
        None for a run the C period does not take (:func:`_c_takes`): the caller runs the
        Python loop. Where the Python loop raises (a value ``math.floor`` or ``int`` refuses:
        a diverged plant), this raises the same exception, the states then not specified."""
        if not _c_takes(sim, seq, threshold_q31, ticks):
            return None
        return _run_sequence(sim, self, seq, threshold_q31, ticks, record)


for _name in STATE_FIELDS:
    setattr(CAxisPlant, _name, _state(_name))


PERIODS_PER_CALL = 4096
"""Periods one ``fcpid_cosim_run`` call runs (and the trace's rows it fills)."""
_INT32 = range(-(1 << 31), 1 << 31)
_INT64 = range(-(1 << 63), 1 << 63)


def _c_takes(sim: CoSimulation, seq: Sequencer, threshold_q31: int, ticks: int) -> bool:
    """Whether the C period runs this: a running sequence of steps at least a tick long,
    every number within its C type. What it does not take (an empty sequence, a step of no
    ticks, where the Python loop raises; out-of-range numbers) runs in Python."""
    estimator = sim.base_rate
    return (ticks > 0 and bool(seq.steps) and seq.index < len(seq.steps)
            and all(0 < st.duration_ticks in _INT32 and st.start in _INT32 and st.end in _INT32
                    and int(st.mode) in _INT32 for st in seq.steps)
            and threshold_q31 in _INT32 and seq.pos_ref in _INT64 and seq.k in _INT32
            and seq.ticks_run in _INT32 and estimator._k_q24 in _INT64
            and estimator._deadband_q31 in _INT32)


_FAILURES = {1: (ValueError, "cannot convert float NaN to integer"),
             2: (OverflowError, "cannot convert float infinity to integer"),
             3: (OverflowError, "the encoder count is beyond int64: the c engine's period "
                                "cannot hold it")}
"""What the Python loop raises where ``fcpid_cosim_run`` stops (``FCPID_COSIM_*``)."""


def _cosim_state(sim: CoSimulation, plant: CAxisPlant, seq: Sequencer, threshold_q31: int
                 ) -> tuple[Any, list[Any]]:
    """The C period's struct from the co-simulation's Python state (and the arrays it points
    into, to keep alive)."""
    s = _ffi.new("fcpid_cosim_t *")
    steps = _ffi.new("fcpid_step_t[]", [(int(st.mode), st.duration_ticks, st.start, st.end,
                                         int(st.stop_on_motion)) for st in seq.steps] or 1)
    c_seq = s.sequencer
    c_seq.steps, c_seq.step_count = steps, len(seq.steps)
    c_seq.index, c_seq.k, c_seq.ticks_run, c_seq.state = (seq.index, seq.k, seq.ticks_run,
                                                          int(seq.state))
    c_seq.pos_ref, s.motion_threshold_q31 = seq.pos_ref, threshold_q31
    s.gyro_bias, s.gyro_noise, s.gyro_lsb = plant.gyro_bias, plant.gyro_noise, plant.gyro_lsb
    fifo = _ffi.new("double[]", list(plant.gyro_fifo) or 1)
    s.fifo, s.fifo_length, s.fifo_head = fifo, len(plant.gyro_fifo), 0
    _, internal, gauss_next = plant.rng.getstate()
    s.rng.mt = list(internal[:624])
    s.rng.index = internal[624]
    s.rng.has_gauss_next = gauss_next is not None
    s.rng.gauss_next = 0.0 if gauss_next is None else gauss_next
    s.oracle = int(plant.oracle)
    s.mark_t, s.mark_impulse = plant._period_mark
    s.period_friction_nm = plant.period_friction_nm
    s.torque_lsb, s.peak_torque_nm = plant.torque_lsb, plant.peak
    s.counts_per_rev = plant.counts_per_rev
    s.gyro_q31 = sim.gyro_q31
    estimator, c_rate = sim.base_rate, s.base_rate
    c_rate.has_last_count = estimator.last_count is not None
    c_rate.last_count = estimator.last_count or 0
    c_rate.filtered_q31, c_rate.k_q24 = estimator.filtered_q31, estimator._k_q24
    c_rate.deadband_q31, c_rate.low_pass = estimator._deadband_q31, int(estimator.low_pass)
    scal = sim.image.header.scalings
    s.gyro_to_q31 = (1 << Q31_FRAC_BITS) / scal.speed_fs_rad_s
    s.q15_to_nm = scal.torque_fs_nm / (1 << Q15_FRAC_BITS)
    s.q31_to_nm = scal.torque_fs_nm / (1 << Q31_FRAC_BITS)
    s.q31_to_rad_s = scal.speed_fs_rad_s / (1 << Q31_FRAC_BITS)
    delay = sim.timing.actuation_delay_s
    s.delay_s = delay
    for prefix, duration in (("delay", delay), ("rest", sim.timing.period_s - delay)):
        n, h, motor_a, gyro_a = plant._coefficients(duration) if duration > 0.0 else (0, 0.0,
                                                                                     0.0, 0.0)
        setattr(s, f"{prefix}_n", n)
        setattr(s, f"{prefix}_h", h)
        setattr(s, f"{prefix}_motor_a", motor_a)
        setattr(s, f"{prefix}_gyro_a", gyro_a)
    return s, [steps, fifo]


def _write_back(s: Any, sim: CoSimulation, plant: CAxisPlant, seq: Sequencer) -> None:
    """The C period's state back into the co-simulation's Python objects."""
    c_seq = s.sequencer
    seq.index, seq.k, seq.ticks_run, seq.pos_ref = (c_seq.index, c_seq.k, c_seq.ticks_run,
                                                    c_seq.pos_ref)
    seq.state = SequencerState(c_seq.state)
    length = s.fifo_length
    plant.gyro_fifo.clear()
    plant.gyro_fifo.extend(s.fifo[(s.fifo_head + i) % length] for i in range(length))
    plant.rng.setstate((3, (*s.rng.mt, s.rng.index),
                        s.rng.gauss_next if s.rng.has_gauss_next else None))
    plant._period_mark = (s.mark_t, s.mark_impulse)
    plant.period_friction_nm = s.period_friction_nm
    estimator = sim.base_rate
    estimator.last_count = s.base_rate.last_count if s.base_rate.has_last_count else None
    estimator.filtered_q31 = s.base_rate.filtered_q31
    sim.gyro_q31 = s.gyro_q31


def _run_sequence(sim: CoSimulation, plant: CAxisPlant, seq: Sequencer, threshold_q31: int,
                  ticks: int, record: bool) -> Trace:
    lib = library()
    columns = len(TRACE_COLUMNS)
    if lib.FCPID_COSIM_COLUMNS != columns:
        raise RuntimeError(f"fcpid_cosim_run writes {lib.FCPID_COSIM_COLUMNS} trace "
                           f"columns, the co-simulation has {columns}")
    s, keep = _cosim_state(sim, plant, seq, threshold_q31)
    controller = _ffi.cast("void *", ctypes.addressof(sim.controller))
    tick = _ffi.cast("fcpid_tick_fn", ctypes.cast(tick_library().fcpid_tick,
                                                   ctypes.c_void_p).value)
    chunks: list[np.ndarray] = []
    start = time.perf_counter()
    ran = 0
    try:
        while ran < ticks:
            chunk = min(PERIODS_PER_CALL, ticks - ran)
            rows = np.empty((chunk if record else 0, columns))
            out = _ffi.cast("double *", rows.ctypes.data) if record else _ffi.NULL
            done = lib.fcpid_cosim_run(s, plant._c, controller, tick, chunk, out)
            chunks.append(rows[:done])
            ran += done
            if done < chunk or s.failed:
                break
    finally:  # the C state moved on: the Python objects follow it, whatever happened
        _write_back(s, sim, plant, seq)
        del keep
    if s.failed:
        kind, message = _FAILURES[s.failed]
        raise kind(message)
    sim.tick_count += ran
    wall = time.perf_counter() - start
    rows = np.concatenate(chunks) if chunks else np.empty((0, columns))
    return Trace({name: rows[:, j].copy() for j, name in enumerate(TRACE_COLUMNS)},
                 sim.timing.period_s, 0, wall)
