"""The platform emulator as a CAN node: SYNC master, sensor frames, actuator frames in.

Every period it advances each axis to the SYNC instant, sends SYNC and then each axis' sensor
frame (gyro and encoder sampled at that instant). An actuator frame takes effect at the virtual
time it finishes on the bus (zero-order hold until the next one).

As a test rig it also takes RIG_CONTROL (restart an axis in a defined state at a given SYNC,
so that experiments are reproducible) and sends RIG_TRUTH, the true inertial angle sampled at
SYNC, after the axis' actuator frame, where it cannot delay the control loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from firmware_sim.engines import default_engine, new_plant
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from protocol import frames as fr
from protocol.frames import Function, RigFlag, StatusBit

Transmit = Callable[[int, bytes, int], None]
NS = 1e-9

_SENSORS_VALID = int(StatusBit.GYRO_VALID | StatusBit.ENCODER_VALID)
"""Status of every sensor frame: the emulated gyro and encoder never fail (enum maths once)."""


@dataclass(frozen=True)
class RigRestart:
    """A pending RIG_CONTROL restart of one axis."""

    at_tick: int
    seed: int
    friction_scale: float
    base_motion: bool
    oracle: bool = False


def _saturate(value: float, bits: int) -> int:
    """A physical value in LSBs -> the nearest signed ``bits``-bit integer, saturating."""
    limit = (1 << (bits - 1)) - 1
    return max(min(math.floor(value + 0.5), limit), -limit - 1)


class PlatformNode:
    """One emulated platform carrying one axis per drive node id."""

    name = "platform"

    def __init__(self, cfg: PlatformConfig, period_ns: int, node_ids: list[int],
                 transmit: Transmit, engine: str | None = None) -> None:
        """``engine``: which plant integrates each axis (:func:`firmware_sim.engines.new_plant`;
        None: the process default when the node is built)."""
        self.cfg = cfg
        self.engine = engine or default_engine()
        self.period_ns = period_ns
        self.transmit = transmit
        self.axis_configs = {n: cfg.with_seed(cfg.seed + i) for i, n in enumerate(node_ids)}
        self.axes = {n: new_plant(c, period_ns * NS, self.engine)
                     for n, c in self.axis_configs.items()}
        self.origin_ns = dict.fromkeys(node_ids, 0)
        """Virtual time of each axis' time zero (its last restart). Plant time is computed
        from integer ns, so a run's float arithmetic does not depend on when it started."""
        self.sensor_ids = {n: fr.can_id(Function.SENSOR, n) for n in node_ids}
        self.actuator_ids = {fr.can_id(Function.ACTUATOR, n): n for n in node_ids}
        self.rig_ids = {fr.can_id(Function.RIG_CONTROL, n): n for n in node_ids}
        self.truth_ids = {n: fr.can_id(Function.RIG_TRUTH, n) for n in node_ids}
        self.pending_restart: dict[int, RigRestart] = {}
        self.truth_enabled: set[int] = set()
        self.truth_pending: dict[int, bytes] = {}
        self.tick = 0
        self.rejected = 0

    def sync(self, now_ns: int) -> None:
        """The SYNC instant of a period: sample every axis, then send SYNC and sensor frames."""
        tick16 = self.tick & 0xFFFF
        tick8 = self.tick & 0xFF
        for n, data in self.truth_pending.items():  # no actuator frame came last period
            self.transmit(self.truth_ids[n], data, 0)
        self.truth_pending.clear()
        self.transmit(fr.SYNC_ID, fr.SYNC.encode(tick16), 0)
        for n, plant in self.axes.items():
            restart = self.pending_restart.get(n)
            if restart is not None and restart.at_tick == tick16:
                plant = self._restart(n, restart, now_ns)
            plant.advance_to((now_ns - self.origin_ns[n]) * NS)
            if plant.oracle:
                plant.end_period()
            self.transmit(self.sensor_ids[n], fr.SENSOR.encode(
                _saturate(plant.sample_gyro() / fr.SPEED_LSB_RAD_S, 32),
                plant.encoder_counts() & 0xFFFF, tick8,
                _SENSORS_VALID), 0)
            if n in self.truth_enabled:
                self.truth_pending[n] = fr.RIG_TRUTH.encode(
                    tick16, _saturate(plant.inertial_angle / fr.ANGLE_TRUTH_LSB_RAD, 32),
                    _saturate(plant.base.angle(plant.t) / fr.BASE_ANGLE_LSB_RAD, 16))
        self.tick += 1

    def _restart(self, n: int, restart: RigRestart, now_ns: int) -> AxisPlant:
        del self.pending_restart[n]
        cfg = self.axis_configs[n].with_seed(restart.seed)
        cfg = cfg.with_friction(drift=cfg.friction.drift * restart.friction_scale)
        if not restart.base_motion:
            cfg = cfg.with_base("none")
        plant = self.axes[n] = new_plant(cfg, self.period_ns * NS, self.engine)
        plant.oracle = restart.oracle
        self.origin_ns[n] = now_ns
        return plant

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int) -> None:
        n = self.actuator_ids.get(arbitration_id)
        if n is None:
            n = self.rig_ids.get(arbitration_id)
            if n is not None:
                self._on_rig_control(n, data)
            return
        if len(data) != fr.ACTUATOR.length:
            self.rejected += 1
            return
        torque, _, enabled = fr.ACTUATOR.unpack(data)
        plant = self.axes[n]
        plant.advance_to((now_ns - self.origin_ns[n]) * NS)
        plant.set_torque_command(torque * fr.TORQUE_LSB_NM if enabled else 0.0)
        truth = self.truth_pending.pop(n, None)
        if truth is not None:
            self.transmit(self.truth_ids[n], truth, 0)

    def _on_rig_control(self, n: int, data: bytes) -> None:
        if len(data) != fr.RIG_CONTROL.length:
            self.rejected += 1
            return
        at_tick, seed, scale, flags, _ = fr.RIG_CONTROL.decode(data)
        if flags & ~int(RigFlag.RESTART | RigFlag.BASE_MOTION | RigFlag.TRUTH
                        | RigFlag.ORACLE) or (
                flags & RigFlag.RESTART and scale == 0):
            self.rejected += 1
            return
        if flags & RigFlag.TRUTH:
            self.truth_enabled.add(n)
        else:
            self.truth_enabled.discard(n)
            self.truth_pending.pop(n, None)
        if flags & RigFlag.RESTART:
            self.pending_restart[n] = RigRestart(at_tick, seed, scale * fr.FRICTION_SCALE_LSB,
                                                 bool(flags & RigFlag.BASE_MOTION),
                                                 bool(flags & RigFlag.ORACLE))
        else:
            self.pending_restart.pop(n, None)
