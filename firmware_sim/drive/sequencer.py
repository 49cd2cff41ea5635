"""The drive-side sequencer: uploaded timed segments, executed tick-exactly (integers only).

Each tick yields the reference (mode, ref, pos_ref) of the current segment: ``ref`` ramps
linearly from ``start`` to ``end`` over ``duration_ticks`` (truncating division, as C's ``/``);
in position mode ``ref`` is the trajectory speed (Q31) and the position target advances by it
every tick, starting from the integrated angle when the sequence started.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.frames import SequencerState
from protocol.modes import ControlMode

_RUNNING = SequencerState.RUNNING  # read every period: see drive/node.py on enum members


@dataclass(frozen=True)
class Step:
    """One segment as the sequencer runs it (``stop_on_motion``: see SegmentFlag)."""

    mode: int
    duration_ticks: int
    start: int
    end: int
    stop_on_motion: bool = False


def ramp_value(start: int, end: int, k: int, duration: int) -> int:
    """start + (end - start)·k/duration with truncation toward zero (C semantics)."""
    delta = end - start
    q = abs(delta) * k // duration
    return start + (q if delta >= 0 else -q)


class Sequencer:
    """State of one uploaded sequence."""

    def __init__(self) -> None:
        self.state = SequencerState.IDLE
        self.steps: tuple[Step, ...] = ()
        self.index = 0
        self.k = 0
        self.ticks_run = 0
        self.first_tick = 0
        self.pos_ref = 0
        self.armed_sync_tick = 0

    def arm(self, steps: tuple[Step, ...], sync_tick: int) -> None:
        """Hold ``steps`` until the period of SYNC counter ``sync_tick`` (low 16 bits)."""
        self.steps = steps
        self.index = 0
        self.ticks_run = 0
        self.armed_sync_tick = sync_tick & 0xFFFF
        self.state = SequencerState.ARMED

    def start(self, steps: tuple[Step, ...], theta_now: int, tick_now: int) -> None:
        self.steps = steps
        self.index = 0
        self.k = 0
        self.ticks_run = 0
        self.first_tick = tick_now
        self.pos_ref = theta_now
        self.state = SequencerState.RUNNING

    def abort(self) -> None:
        if self.state in (SequencerState.RUNNING, SequencerState.ARMED):
            self.state = SequencerState.ABORTED

    @property
    def running(self) -> bool:
        return self.state == _RUNNING

    def next_reference(self, speed_q31: int = 0, motion_threshold_q31: int = 0
                       ) -> tuple[int, int, int]:
        """The reference for this tick; moves to DONE after the last tick of the last segment.
        A stop-on-motion segment ends as soon as |speed_q31| exceeds the threshold."""
        step = self.steps[self.index]
        if step.stop_on_motion and abs(speed_q31) > motion_threshold_q31 and self.k:
            self.k = 0
            self.index += 1
            if self.index >= len(self.steps):
                self.state = SequencerState.DONE
                self.index = len(self.steps) - 1
                return int(ControlMode.DISABLED), 0, self.pos_ref
            step = self.steps[self.index]
        ref = ramp_value(step.start, step.end, self.k, step.duration_ticks)
        if step.mode == ControlMode.POSITION:
            self.pos_ref += ref
        self.k += 1
        self.ticks_run += 1
        if self.k >= step.duration_ticks:
            self.k = 0
            self.index += 1
            if self.index >= len(self.steps):
                self.state = SequencerState.DONE
                self.index = len(self.steps) - 1
        return step.mode, ref, self.pos_ref
