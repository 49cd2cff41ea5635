"""The platform emulator as a CAN node: SYNC master, sensor frames, actuator frames in.

Every period it advances each axis to the SYNC instant, sends SYNC and then each axis' sensor
frame (gyro and encoder sampled at that instant). An actuator frame takes effect at the virtual
time it finishes on the bus (zero-order hold until the next one).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.plant import AxisPlant
from protocol import frames as fr
from protocol.frames import Function, StatusBit

Transmit = Callable[[int, bytes, int], None]
NS = 1e-9


class PlatformNode:
    """One emulated platform carrying one axis per drive node id."""

    name = "platform"

    def __init__(self, cfg: PlatformConfig, period_ns: int, node_ids: list[int],
                 transmit: Transmit) -> None:
        self.cfg = cfg
        self.period_ns = period_ns
        self.transmit = transmit
        self.axes = {
            n: AxisPlant(cfg.with_seed(cfg.seed + i), period_ns * NS)
            for i, n in enumerate(node_ids)
        }
        self.sensor_ids = {n: fr.can_id(Function.SENSOR, n) for n in node_ids}
        self.actuator_ids = {fr.can_id(Function.ACTUATOR, n): n for n in node_ids}
        self.tick = 0
        self.rejected = 0

    def sync(self, now_ns: int) -> None:
        """The SYNC instant of a period: sample every axis, then send SYNC and sensor frames."""
        t = now_ns * NS
        tick8 = self.tick & 0xFF
        self.transmit(fr.SYNC_ID, fr.SYNC.encode(self.tick & 0xFFFF), 0)
        for n, plant in self.axes.items():
            plant.advance_to(t)
            gyro = plant.sample_gyro() / fr.SPEED_LSB_RAD_S
            gyro_raw = max(min(math.floor(gyro + 0.5), 0x7FFFFFFF), -0x80000000)
            self.transmit(self.sensor_ids[n], fr.SENSOR.encode(
                gyro_raw, plant.encoder_counts() & 0xFFFF, tick8,
                int(StatusBit.GYRO_VALID | StatusBit.ENCODER_VALID)), 0)
        self.tick += 1

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int) -> None:
        n = self.actuator_ids.get(arbitration_id)
        if n is None:
            return
        if len(data) != fr.ACTUATOR.length:
            self.rejected += 1
            return
        torque, _, enabled = fr.ACTUATOR.decode(data)
        plant = self.axes[n]
        plant.advance_to(now_ns * NS)
        plant.set_torque_command(torque * fr.TORQUE_LSB_NM if enabled else 0.0)
