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

from firmware.build import artefact
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant

_CDEF = """
typedef struct {
    double f_k, d_f, w_s, m_v, slip;
} fcpid_plant_friction_t;
typedef struct {
    int32_t rigid, memory, base_kind, base_count;
    double j_m, j_l, k_s, c_s;
    double sigma0, sigma1, elastic_fraction;
    fcpid_plant_friction_t cw, ccw;
    double age_cap_s, ripple, ripple_n;
    double base_amplitude, base_omega;
    const double *base_times, *base_angles;
    double t, z, age_s, theta_m, w_m, theta_l, w_l, torque_nm, torque_cmd_nm, gyro_state;
    double friction_nm, friction_impulse_nms;
} fcpid_plant_t;
void fcpid_plant_advance(fcpid_plant_t *p, int32_t n, double h, double motor_a, double gyro_a);
double fcpid_plant_base_angle(const fcpid_plant_t *p, double t);
"""
STATE_FIELDS = ("t", "z", "age_s", "theta_m", "w_m", "theta_l", "w_l", "torque_nm",
                "torque_cmd_nm", "gyro_state", "friction_nm", "friction_impulse_nms")
"""The plant's integrated state, SI units: what the C struct holds and the Python plant's
attributes of the same names read and write."""
BASE_KINDS = {"none": 0, "sine": 1, "file": 2}
"""The C code's numbers of the base motions (``FCPID_BASE_*``)."""

_ffi = cffi.FFI()
_ffi.cdef(_CDEF)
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
        c.base_kind = BASE_KINDS[base.kind]
        c.base_amplitude, c.base_omega = base.amplitude, base.omega
        self._base_arrays = (_ffi.new("double[]", base.times), _ffi.new("double[]", base.angles))
        c.base_times, c.base_angles = self._base_arrays
        c.base_count = len(base.times)

    def advance(self, duration_s: float) -> None:
        """Integrate the axis over ``duration_s`` with the current torque command held."""
        if duration_s <= 0.0:
            return
        n, h, motor_a, gyro_a = self._coefficients(duration_s)
        self._advance(self._address, n, h, motor_a, gyro_a)


for _name in STATE_FIELDS:
    setattr(CAxisPlant, _name, _state(_name))
