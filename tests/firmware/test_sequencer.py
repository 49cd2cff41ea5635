"""The C drive's sequencer and base-rate estimate (firmware/src/fcpid_sequencer.c) against
their reference models, firmware_sim/drive/sequencer.py and firmware_sim/sensing.py, tick by
tick on anything hypothesis draws: segments of every mode and extreme values, stop on motion,
encoder wraps, every gain the int64 takes."""

from __future__ import annotations

import ctypes

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware.sequencer import (
    CBaseRate,
    CSequencer,
    CStep,
    base_rate_update,
    ramp_value,
    sequencer_next,
)
from firmware_sim.drive.sequencer import Sequencer, Step
from firmware_sim.drive.sequencer import ramp_value as python_ramp
from firmware_sim.sensing import BaseRateEstimator
from protocol.frames import SequencerState

INT32 = st.integers(-(1 << 31), (1 << 31) - 1)
STEPS = st.lists(st.builds(Step, mode=st.integers(0, 3), duration_ticks=st.integers(1, 40),
                           start=INT32, end=INT32, stop_on_motion=st.booleans()),
                 min_size=1, max_size=5)


@settings(max_examples=400, deadline=None)
@given(steps=STEPS, theta=st.integers(-(1 << 40), 1 << 40),
       speeds=st.lists(INT32, min_size=1, max_size=120), threshold=st.integers(0, 1 << 31))
def test_the_c_sequencer_gives_the_python_sequencers_references(
        steps: list[Step], theta: int, speeds: list[int], threshold: int) -> None:
    python = Sequencer()
    python.start(tuple(steps), theta, 0)
    array = (CStep * len(steps))(*[CStep(s.mode, s.duration_ticks, s.start, s.end,
                                         int(s.stop_on_motion)) for s in steps])
    c = CSequencer(steps=ctypes.cast(array, ctypes.POINTER(CStep)), step_count=len(steps),
                   state=int(SequencerState.RUNNING), pos_ref=theta)
    threshold = min(threshold, (1 << 31) - 1)
    for speed in speeds:
        if python.state != SequencerState.RUNNING:
            break
        mode, ref, pos_ref = python.next_reference(speed, threshold)
        assert sequencer_next(c, speed, threshold) == (mode, ref)
        assert (c.pos_ref, c.state, c.index, c.k, c.ticks_run) == (
            pos_ref, int(python.state), python.index, python.k, python.ticks_run)


@settings(max_examples=400, deadline=None)
@given(start=INT32, end=INT32, duration=st.integers(1, (1 << 31) - 1), data=st.data())
def test_the_ramp_truncates_as_the_python_ramp(start: int, end: int, duration: int,
                                               data: st.DataObject) -> None:
    k = data.draw(st.integers(0, duration))
    assert ramp_value(start, end, k, duration) == python_ramp(start, end, k, duration)


@settings(max_examples=400, deadline=None)
@given(k_q24=st.integers(-(1 << 63), (1 << 63) - 1) | st.integers(-(1 << 40), 1 << 40),
       deadband=st.integers(0, (1 << 31) - 1) | st.integers(1 << 31, 1 << 40),
       low_pass=st.booleans(),
       samples=st.lists(st.tuples(INT32, st.integers(0, 0xFFFF)), min_size=1, max_size=60))
def test_the_c_base_rate_gives_the_python_estimate(k_q24: int, deadband: int, low_pass: bool,
                                                  samples: list[tuple[int, int]]) -> None:
    python = BaseRateEstimator.__new__(BaseRateEstimator)
    python._k_q24, python._deadband_q31, python.low_pass = k_q24, deadband, low_pass
    python.reset()
    c = CBaseRate(filtered_q31=python.filtered_q31, low_pass=int(low_pass),
                  deadband_q31=deadband, k_q24=k_q24)
    for gyro, count in samples:
        assert base_rate_update(c, gyro, count) == python.update(gyro, count)
        assert c.filtered_q31 == python.filtered_q31
