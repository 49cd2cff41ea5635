"""Run a drive-side sequence and collect what it did, tick by tick.

:class:`BusSequenceRunner` runs it on the drive's sequencer over CAN (embedded emulator,
``fcpid sim`` or a real drive). Telemetry comes from the drive's frames; the true inertial
angle from the emulator's RIG_TRUTH frames when a :class:`Rig` is present. For calibration
and batch studies (``fcpid campaign``), :mod:`workbench.cosim_runner` gives the same
:class:`RunTrace` from the lockstep co-simulation (one of the host modules that may start
an emulator: docs/architecture.md §2).

Reproducibility over the bus: with a rig, every run is *armed* for a SYNC a little ahead
(routine SEQUENCER_AT) and the rig restarts the axis at that same SYNC (RIG_CONTROL). From
that instant the run depends only on the seed, the images and the segments; the host sends
nothing while it runs (it waits on the SYNC counter it sees), so no host frame can shift the
control loop's frames on the bus.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import numpy as np

from host.client import DriveClient, DriveError
from protocol.frames import TELEMETRY_TRACKING, RigFlag, SequencerState, member_name
from protocol.uds import Did, Nrc, SegmentSpec

EXPERIMENT_TELEMETRY_MASK = TELEMETRY_TRACKING
"""Telemetry A and B: reference, feed-forward, measured speed and command (DID 0xFD23), every
tick while the runner holds the axis: the axis under investigation gets full-rate telemetry."""
ENCODER_TELEMETRY_MASK = TELEMETRY_TRACKING | 0x08
"""Telemetry A, B and D: the experiment's columns plus the encoder (identification's torque
tests measure angle against torque; they need no truth frame)."""
FIRST_ARM_MARGIN_TICKS = 400
MAX_ARM_MARGIN_TICKS = 25_000


@dataclass
class RunTrace:
    """One sequence, one entry per tick (SI units). ``inertial_angle_rad`` and
    ``base_angle_rad`` are the emulator's truth (None without a rig)."""

    reference_rad_s: np.ndarray
    measured_rad_s: np.ndarray
    command_nm: np.ndarray
    feedforward_nm: np.ndarray
    period_s: float
    inertial_angle_rad: np.ndarray | None = None
    base_angle_rad: np.ndarray | None = None
    encoder_counts: np.ndarray | None = None
    """The encoder reading each tick used, unwrapped (counts; None unless telemetry D ran)."""
    friction_nm: np.ndarray | None = None
    """The plant's friction torque each tick: the emulator's truth, which only the
    co-simulation records (None over a bus)."""

    def __len__(self) -> int:
        return len(self.measured_rad_s)

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(len(self)) * self.period_s


@dataclass
class Rig:
    """The emulator's test-rig controls for one axis; ``seed`` numbers the runs' noise."""

    seed: int = 0
    friction_scale: float = 1.0
    runs: int = 0
    oracle: bool = False
    """Restarted axes run the oracle compensation (RigFlag.ORACLE)."""

    def next_seed(self) -> int:
        self.runs += 1
        return (self.seed + self.runs - 1) & 0xFFFF


class BusSequenceRunner:
    """Runs sequences on a drive through :class:`DriveClient`."""

    def __init__(self, client: DriveClient, rig: Rig | None = None,
                 encoder: bool = False) -> None:
        """``encoder``: collect the encoder column (telemetry D) instead of the rig's truth."""
        self.client = client
        self.rig = rig
        self.encoder = encoder
        header = client.image_header()
        self.period_s = header.scalings.period_s
        self.margin = FIRST_ARM_MARGIN_TICKS
        self.sim_ticks = 0
        self._schedule = (client.read(Did.TELEMETRY_DIVIDER), client.read(Did.TELEMETRY_FRAMES))
        client.write(Did.TELEMETRY_DIVIDER, struct.pack(">H", 1))
        client.write(Did.TELEMETRY_FRAMES, bytes((ENCODER_TELEMETRY_MASK if encoder
                                                  else EXPERIMENT_TELEMETRY_MASK,)))

    def close(self) -> None:
        """Leave the rig idle (no truth frames, nothing pending) and the drive's telemetry
        schedule as it was."""
        if self.rig is not None:
            self.client.rig_control(0, 0, 1.0, 0)
        divider, frames = self._schedule
        self.client.write(Did.TELEMETRY_DIVIDER, divider)
        self.client.write(Did.TELEMETRY_FRAMES, frames)

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace:
        """Run ``segments`` and return their telemetry (and truth, with a rig)."""
        reader = self.client.reader
        with reader.lock:
            reader.rows.clear()
            reader.truth.clear()
            reader.keep_samples = True
        try:
            if self.rig is None:
                self.client.run_sequence(segments)
                start = None
            else:
                start = self._arm(segments, base_motion)
            results = self._wait(segments, start)
            return self._collect(results, start)
        finally:
            with reader.lock:
                reader.keep_samples = False

    def _sync_now(self) -> int:
        deadline = time.monotonic() + 5.0
        while self.client.reader.sync_tick is None:
            if time.monotonic() > deadline:
                raise DriveError("no SYNC on the bus")
            self.client.check_link()
            time.sleep(0.005)
        return self.client.reader.sync_tick

    def _arm(self, segments: list[SegmentSpec], base_motion: bool) -> int:
        rig = self.rig
        assert rig is not None
        seed = rig.next_seed()
        flags = int(RigFlag.RESTART | (0 if self.encoder else RigFlag.TRUTH)
                    | (RigFlag.BASE_MOTION if base_motion else 0)
                    | (RigFlag.ORACLE if rig.oracle else 0))
        while True:
            start = self._sync_now() + self.margin
            self.client.rig_control(start, seed, rig.friction_scale, flags)
            try:
                self.client.arm_sequence(start, segments)
                return start
            except DriveError as exc:
                if exc.nrc != Nrc.REQUEST_OUT_OF_RANGE or self.margin >= MAX_ARM_MARGIN_TICKS:
                    raise
                self.margin = min(2 * self.margin, MAX_ARM_MARGIN_TICKS)  # the host was slow

    def _wait(self, segments: list[SegmentSpec], start: int | None) -> dict[str, int]:
        total = sum(s.duration_ticks for s in segments)
        deadline = time.monotonic() + 120 + 5 * total * self.period_s
        if start is not None:
            # passive: nothing goes on the bus until the drive has run the whole sequence
            while self.client.reader.sync_tick < start + total + 2:
                if time.monotonic() > deadline:
                    raise DriveError("sequence did not finish")
                self.client.check_link()
                time.sleep(0.01)
        while True:
            results = self.client.sequence_results()
            if results["state"] not in (SequencerState.RUNNING, SequencerState.ARMED):
                break
            if time.monotonic() > deadline:
                raise DriveError("sequence did not finish")
            time.sleep(0.02)
        if results["state"] != SequencerState.DONE:
            raise DriveError("sequence ended in state "
                             f"{member_name(SequencerState, results['state'])}")
        return results

    def _collect(self, results: dict[str, int], start: int | None) -> RunTrace:
        reader = self.client.reader
        first, count = results["first_tick"], results["ticks_run"]
        names = ["reference_rad_s", "measured_rad_s", "command_nm", "feedforward_nm"]
        if self.encoder:
            names.append("encoder_counts")
        columns = {name: np.full(count, np.nan) for name in names}
        deadline = time.monotonic() + 10.0
        # Rows carry the reader's unwrapped tick; the sequence's first tick is the first row
        # with the same low 16 bits (rows were cleared before the run, which starts within
        # 65536 ticks of that), so a run longer than the 16-bit counter still lines up.
        origin: int | None = None
        done = 0
        while True:
            last_call = time.monotonic() > deadline
            with reader.lock:
                rows = reader.rows[done:]
            if not last_call:
                rows = rows[:-1]  # the newest row may still wait for its B and D frames
            done += len(rows)
            for row in rows:
                tick = int(row["tick"])
                if origin is None:
                    if (tick - first) & 0xFFFF:
                        continue
                    origin = tick
                k = tick - origin
                if 0 <= k < count and "command_nm" in row and "reference_rad_s" in row:
                    for name, column in columns.items():
                        column[k] = row.get(name, np.nan)
            if last_call or not any(np.isnan(c).any() for c in columns.values()):
                break
            time.sleep(0.02)
        lost = max(int(np.isnan(c).sum()) for c in columns.values())
        if lost:
            raise DriveError(f"{lost} of {count} telemetry ticks lost")
        if self.encoder:
            columns["encoder_counts"] = unwrap_counts(columns["encoder_counts"])
        angle = base = None
        if start is not None and not self.encoder:
            with reader.lock:
                truth = dict(reader.truth)
            pairs = [truth.get(start + k) for k in range(count)]
            missing = sum(p is None for p in pairs)
            if missing:
                raise DriveError(f"{missing} of {count} RIG_TRUTH ticks lost")
            angle = np.array([p[0] for p in pairs])
            base = np.array([p[1] for p in pairs])
        self.sim_ticks += count
        return RunTrace(period_s=self.period_s, inertial_angle_rad=angle, base_angle_rad=base,
                        **columns)


def unwrap_counts(low16: np.ndarray) -> np.ndarray:
    """Low 16 bits of an encoder count, tick by tick -> the count unwrapped from the first
    reading (int64): a real axis moves far less than 32768 counts per period."""
    steps = (np.diff(low16.astype(np.int64)) + 32768) % 65536 - 32768
    return np.concatenate(([0], np.cumsum(steps))).astype(np.int64)


def detect_rig(client: DriveClient, timeout_s: float = 1.0) -> bool:
    """True when the bus has the emulator's test rig for this axis (it answers RIG_CONTROL
    with RIG_TRUTH frames); a real drive's bus has none."""
    reader = client.reader
    with reader.lock:
        before = reader.counts["RIG_TRUTH"]
    client.rig_control(0, 0, 1.0, int(RigFlag.TRUTH))
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            with reader.lock:
                if reader.counts["RIG_TRUTH"] > before:
                    return True
            time.sleep(0.01)
        return False
    finally:
        client.rig_control(0, 0, 1.0, 0)
