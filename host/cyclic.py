"""The cyclic frames of one drive as python-can hears them: telemetry decoded to SI units
tick by tick, lost ticks counted (:class:`CyclicReader`)."""

from __future__ import annotations

import threading
from collections import defaultdict
from dataclasses import dataclass, field

import can

from protocol import frames as fr


@dataclass
class TelemetrySample:
    """One tick of telemetry, decoded to SI units (None until all three frames arrived)."""

    tick: int
    values: dict[str, float] = field(default_factory=dict)


class CyclicReader(can.Listener):
    """Collects and decodes the cyclic frames of one node; detects lost telemetry ticks."""

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.lock = threading.Lock()
        self.counts: dict[str, int] = defaultdict(int)
        self.last: dict[str, dict[str, float]] = {}
        self.rows: list[dict[str, float | int]] = []
        self.keep_samples = False
        self.lost_ticks = 0
        """Telemetry samples missing from the stream, at the drive's announced stride."""
        self.telemetry_ticks = 0
        """Telemetry samples received (one per sending period, whatever the mask)."""
        self.telemetry_stride: int | None = None
        """The drive's telemetry divider, from its heartbeat (None until the first one)."""
        self._unaccounted_steps: list[int] = []
        self._paused = False
        self.last_tick: int | None = None
        self.first_tick: int | None = None
        """The drive tick of the first sample, unwrapped as :attr:`rows` are."""
        self._unwrapped = -1
        self.emergencies: list[tuple[int, int]] = []
        self.unknown_values: dict[str, int] = defaultdict(int)
        """Frames whose enumerated field held a value the protocol does not define, by
        ``FRAME.field`` (a newer or faulty drive): counted, the frame kept as it came."""
        self.sync_tick: int | None = None
        """The latest SYNC counter, unwrapped (None before the first SYNC)."""
        self.truth: dict[int, tuple[float, float]] = {}
        """While :attr:`keep_samples`: RIG_TRUTH (inertial angle, base angle in rad) by
        unwrapped SYNC counter."""
        self.ids = {fr.can_id(spec.function, node_id): spec for spec in fr.CYCLIC_FRAMES
                    if spec.function is not None}
        self.ids[fr.SYNC_ID] = fr.SYNC

    def on_message_received(self, msg: can.Message) -> None:
        spec = self.ids.get(msg.arbitration_id)
        if spec is None or msg.is_extended_id:
            return
        try:
            values = spec.physical(bytes(msg.data))
        except fr.FrameError:
            return
        unknown = spec.unknown_values(values)
        with self.lock:
            self.counts[spec.name] += 1
            self.last[spec.name] = values
            for name in unknown:
                self.unknown_values[f"{spec.name}.{name}"] += 1
            if spec is fr.SYNC:
                tick = int(values["tick"])
                self.sync_tick = tick if self.sync_tick is None else (
                    self.sync_tick + ((tick - self.sync_tick) & 0xFFFF))
            elif spec is fr.RIG_TRUTH:
                if self.keep_samples and self.sync_tick is not None:
                    # sent in the period it was sampled in: unwrap against the latest SYNC
                    tick = self.sync_tick - ((self.sync_tick - int(values["tick"])) & 0xFFFF)
                    self.truth[tick] = (values["inertial_angle"], values["base_angle"])
            elif spec is fr.EMERGENCY:
                self.emergencies.append((int(values["error_code"]), int(values["tick"])))
            elif spec is fr.HEARTBEAT:
                stride = int(values["telemetry_divider"])
                if stride:
                    self.telemetry_stride = stride
                    for step in self._unaccounted_steps:  # seen before the stride was known
                        self.lost_ticks += (step - 1) // stride
                    self._unaccounted_steps.clear()
                else:  # telemetry off or held back: the gap until it resumes is no loss
                    self._paused = True
            if spec in fr.TELEMETRY_FRAMES:
                tick = int(values["tick"])
                if tick != self.last_tick:  # the first frame of a sample, whatever the mask
                    if self.last_tick is not None:
                        step = (tick - self.last_tick) & 0xFFFF
                        if self._paused:
                            self._paused = False
                        elif self.telemetry_stride is None:
                            self._unaccounted_steps.append(step)
                        else:  # a step up to the stride is none lost (a change of stride)
                            self.lost_ticks += (step - 1) // self.telemetry_stride
                        self._unwrapped += step
                    else:
                        self._unwrapped = self.first_tick = tick
                    self.last_tick = tick
                    self.telemetry_ticks += 1
                    if self.keep_samples:
                        self.rows.append({"tick": self._unwrapped})
                if self.keep_samples and self.rows and tick == self.last_tick:
                    row = self.rows[-1]
                    for name, value in values.items():
                        if name != "tick":
                            row[TELEMETRY_COLUMNS.get(name, name)] = value


    @property
    def span_ticks(self) -> int:
        """Drive ticks from the first sample to the latest, both included (0 before any)."""
        return 0 if self.first_tick is None else self._unwrapped - self.first_tick + 1


TELEMETRY_COLUMNS = {
    "reference": "reference_rad_s", "feedforward": "feedforward_nm", "measured": "measured_rad_s",
    "command": "command_nm", "u_p": "u_p_nm", "u_i": "u_i_nm", "u_d": "u_d_nm",
    "u_g": "u_g_nm", "state": "state", "flags": "flags", "encoder": "encoder_counts",
}
"""Telemetry field -> CSV column (units in the names)."""


