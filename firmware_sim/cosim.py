"""Cycle-accurate co-simulation of the controller image and the platform, in virtual time.

Per control period n (docs/architecture.md §7), starting at ``t_n = n·T``:

1. the gyro is sampled at ``t_n``;
2. the sensor frame crosses the bus (worst-case stuffed 8-byte frame at the bitrate);
3. the controller image runs in its compute slot;
4. the actuator frame crosses the bus;
5. the torque command takes effect at ``t_n + delay`` and is held (zero-order hold) until the
   next one. Hence the one-sample delay of digital control.

The plant is integrated piecewise over ``[t_n, t_n + delay)`` with the old command and then over
``[t_n + delay, t_{n+1})`` with the new one. Virtual time never comes from the wall clock.
Real-time mode paces the same loop by the wall clock and counts missed deadlines. For the frame
level (several nodes, arbitration) see :mod:`firmware_sim.simbus`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.drive.sequencer import Sequencer
from firmware_sim.engines import TickEngine, new_controller, new_plant
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from firmware_sim.sensing import BaseRateEstimator
from protocol.canbits import frame_time_s, worst_case_frame_bits
from protocol.image import ControllerImage
from protocol.modes import ControlMode
from protocol.scaling import INT32_MAX, INT32_MIN, Q15_FRAC_BITS, Q31_FRAC_BITS

Reference = Callable[[int], tuple[int, int, int] | None]
"""tick -> (mode, ref, pos_ref): the reference programme in the image's integer formats; None
ends the run before that tick (a drive-side sequence that has finished; the plant was already
sampled for it, so such a run is not continued). The programme may read
:attr:`CoSimulation.gyro_q31`, the tick's gyro sample as the controller gets it (a sequencer's
stop-on-motion looks at it, as on the drive)."""


@dataclass(frozen=True)
class Timing:
    """Where inside each period things happen (seconds after the sampling instant)."""

    period_s: float
    sensor_frame_s: float
    compute_s: float
    actuator_frame_s: float

    @property
    def actuation_delay_s(self) -> float:
        """From the gyro sample to the new torque command taking effect."""
        return self.sensor_frame_s + self.compute_s + self.actuator_frame_s

    @classmethod
    def for_platform(cls, cfg: PlatformConfig, period_s: float) -> Timing:
        frame = frame_time_s(worst_case_frame_bits(8), cfg.timing.bitrate)
        timing = cls(period_s, frame, cfg.timing.compute_slot_s, frame)
        if timing.actuation_delay_s >= period_s:
            raise ValueError(f"sensor frame + compute + actuator frame "
                             f"({timing.actuation_delay_s * 1e3:.3f} ms) do not fit the "
                             f"{period_s * 1e3:.3f} ms period at {cfg.timing.bitrate} bit/s")
        return timing


TRACE_COLUMNS = (
    "t_s", "mode", "ref_raw", "gyro_rad_s", "speed_rad_s", "relative_speed_rad_s",
    "inertial_angle_rad", "relative_angle_rad", "base_angle_rad", "r_rad_s", "cmd_nm",
    "ff_nm", "u_pid_nm", "motor_torque_nm", "friction_nm", "static_active", "encoder_counts",
    "observer_nm",
)
"""Columns of a recorded trace (units in the names)."""


@dataclass
class Trace:
    """Per-tick record of a run; each column a numpy array (see :data:`TRACE_COLUMNS`)."""

    columns: dict[str, np.ndarray]
    period_s: float
    missed_deadlines: int = 0
    wall_s: float = 0.0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["t_s"])


@dataclass
class CoSimulation:
    """The controller image and the plant in lockstep. Reusable: :meth:`run` continues from
    where the previous call stopped (virtual time and tick count carry on). ``engine``: which
    implementation of the tick (and the plant) runs (:mod:`firmware_sim.engines`; None: the
    process default)."""

    image: ControllerImage
    platform: PlatformConfig
    realtime: bool = False
    oracle: bool = False
    """The test rig's oracle compensation: the plant's friction of the previous period added
    to every torque command (:meth:`AxisPlant.set_torque_command`)."""
    engine: str | None = None
    controller: TickEngine = field(init=False)
    plant: AxisPlant = field(init=False)
    timing: Timing = field(init=False)
    tick_count: int = field(init=False, default=0)
    gyro_q31: int = field(init=False, default=0)
    """The current tick's gyro sample, Q31 of the image's full-scale speed."""

    def __post_init__(self) -> None:
        scal = self.image.header.scalings
        self.controller = new_controller(self.image, self.engine)
        self.plant = new_plant(self.platform, scal.period_s, self.engine)
        self.plant.oracle = self.oracle
        self.timing = Timing.for_platform(self.platform, scal.period_s)
        self.base_rate = BaseRateEstimator.for_image(self.platform.encoder.counts_per_rev,
                                                     self.image)

    def run(self, ticks: int, reference: Reference, record: bool = True,
            progress: Callable[[int], None] | None = None) -> Trace:
        """Run ``ticks`` control periods, or until the reference programme ends; returns the
        trace (empty columns if not recording)."""
        scal = self.image.header.scalings
        gyro_to_q31 = (1 << Q31_FRAC_BITS) / scal.speed_fs_rad_s
        q15_to_nm = scal.torque_fs_nm / (1 << Q15_FRAC_BITS)
        q31_to_nm = scal.torque_fs_nm / (1 << Q31_FRAC_BITS)
        q31_to_rad_s = scal.speed_fs_rad_s / (1 << Q31_FRAC_BITS)
        delay = self.timing.actuation_delay_s
        rest = self.timing.period_s - delay
        plant, ctl = self.plant, self.controller
        tick, advance, set_cmd, sample = ctl.tick, plant.advance, plant.set_torque_command, \
            plant.sample_gyro
        base_rate, encoder = self.base_rate.update, plant.encoder_counts
        end_period = plant.end_period
        rows: list[tuple] = []
        append = rows.append
        missed = 0
        wall_start = time.perf_counter()
        period = self.timing.period_s
        n0 = self.tick_count
        ran = 0
        for i in range(ticks):
            n = n0 + i
            gyro = sample()
            end_period()
            q = gyro * gyro_to_q31
            q = int(q + 0.5) if q >= 0 else -int(0.5 - q)
            q = INT32_MAX if q > INT32_MAX else INT32_MIN if q < INT32_MIN else q
            counts = encoder()
            w_b = base_rate(q, counts & 0xFFFF)
            self.gyro_q31 = q
            step = reference(n)
            if step is None:
                break
            mode, ref, pos_ref = step
            cmd = tick(q, mode, ref, pos_ref, w_b)
            advance(delay)
            set_cmd(cmd * q15_to_nm)
            if record:
                t = plant.t
                append((t - delay, mode, ref, gyro, plant.w_l, plant.relative_speed,
                        plant.theta_l, plant.relative_angle(), plant.base.angle(t - delay),
                        ctl.r_q31 * q31_to_rad_s, cmd * q15_to_nm, ctl.ff_q15 * q15_to_nm,
                        ctl.u_pid_q31 * q31_to_nm, plant.torque_nm, plant.friction_nm,
                        int(ctl.static_active), counts, ctl.obs_q31 * q31_to_nm))
            advance(rest)
            if self.realtime and not _sleep_until(wall_start + (i + 1) * period):
                missed += 1
            if progress is not None and (i & 1023) == 0:
                progress(i)
            ran = i + 1
        self.tick_count = n0 + ran
        return _trace_of(rows, self.timing.period_s, missed, time.perf_counter() - wall_start)

    def run_sequence(self, seq: Sequencer, threshold_q31: int, ticks: int,
                     record: bool = True) -> Trace:
        """:meth:`run` with the reference programme of a started ``seq`` (a drive's
        sequencer; stop-on-motion segments end when |gyro| exceeds ``threshold_q31``, Q31).
        On the c engine every period runs in C (``firmware.plant``), the same trace and
        states bit for bit; in real time, or on the other engines, the loop above."""
        fast = getattr(self.plant, "run_sequence", None)
        if fast is not None and not self.realtime:
            trace: Trace | None = fast(self, seq, threshold_q31, ticks, record)
            if trace is not None:
                return trace
        return self.run(ticks, _sequence_reference(self, seq, threshold_q31), record)


def _sequence_reference(sim: CoSimulation, seq: Sequencer, threshold_q31: int) -> Reference:
    """The reference programme of a drive's sequencer: its next reference each period, None
    once it is done (a stop-on-motion segment reads the period's gyro sample)."""

    def reference(n: int) -> tuple[int, int, int] | None:
        if not seq.running:
            return None
        return seq.next_reference(sim.gyro_q31, threshold_q31)

    return reference


def _sleep_until(deadline: float) -> bool:
    """Sleep until ``deadline`` (time.perf_counter() seconds); False if it has passed."""
    slack = deadline - time.perf_counter()
    if slack <= 0:
        return False
    time.sleep(slack)
    return True


def _trace_of(rows: list[tuple], period_s: float, missed: int, wall_s: float) -> Trace:
    """The trace of the recorded rows (TRACE_COLUMNS each; empty columns without rows)."""
    if rows:
        arr = np.array(rows, dtype=float)
        columns = {name: arr[:, j] for j, name in enumerate(TRACE_COLUMNS)}
    else:
        columns = {name: np.zeros(0) for name in TRACE_COLUMNS}
    return Trace(columns, period_s, missed, wall_s)


def constant_reference(mode: ControlMode, ref: int = 0, pos_ref: int = 0) -> Reference:
    """A reference programme that never changes."""
    value = (int(mode), ref, pos_ref)
    return lambda n: value
