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
from operator import attrgetter
from typing import Any

import cffi

from firmware.build import FIRMWARE_DIR, artefact
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant

HEADER = FIRMWARE_DIR / "sim" / "fcpid_plant.h"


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
_ffi.cdef(_declarations(HEADER.read_text(encoding="utf-8")))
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


def base_kind(kind: str) -> int:
    """The C code's number of a base motion (``FCPID_BASE_NONE`` for ``"none"``, ...)."""
    return int(getattr(_constants(), f"FCPID_BASE_{kind.upper()}"))


_constants_lib: Any = None


def _constants() -> Any:
    """The header's constants (cffi reads them from the declarations, no library needed)."""
    global _constants_lib
    if _constants_lib is None:
        _constants_lib = _ffi.dlopen(None)
    return _constants_lib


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


for _name in STATE_FIELDS:
    setattr(CAxisPlant, _name, _state(_name))
