"""Exp. 2's search for the lowest smooth speed, on runners whose roughness is known."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from host.experiments import lowest_smooth_speed
from host.metrics import ARCSEC, SMOOTH_LIMIT_RAD
from host.sequence import RunTrace
from protocol.image import ControllerImage
from protocol.uds import SegmentSpec


class KnownRoughness:
    """Tracks a position ramp exactly, but with a 20″ wobble at the speeds ``rough(v °/s)``
    says are rough (5″ elsewhere, under the 10″ limit)."""

    period_s = 1e-3

    def __init__(self, scalings, rough: Callable[[float], bool]) -> None:
        self.scalings = scalings
        self.rough = rough
        self.speeds: list[float] = []

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace:
        (segment,) = segments
        v = self.scalings.speed_from_q31(segment.start)
        self.speeds.append(math.degrees(v))
        t = np.arange(segment.duration_ticks) * self.period_s
        wobble = (20.0 if self.rough(math.degrees(v)) else 5.0) * ARCSEC
        zeros = np.zeros_like(t)
        return RunTrace(zeros, zeros, zeros, zeros, self.period_s,
                        inertial_angle_rad=v * t + wobble * np.sin(2 * math.pi * t))


def _search(pid_image: ControllerImage, rough: Callable[[float], bool]):
    runner = KnownRoughness(pid_image.header.scalings, rough)
    return lowest_smooth_speed(runner, pid_image.header.scalings, duration_s=3.0), runner


def test_monotonic_roughness_is_bisected_to_the_resolution(pid_image: ControllerImage) -> None:
    search, _ = _search(pid_image, lambda v: v < 0.0328)
    assert search.lowest_deg_s == pytest.approx(0.0328, rel=0.05)
    assert search.lowest_deg_s >= 0.0328 and not search.reason
    assert all(v < 0.0328 for v in search.rough_deg_s)


def test_smooth_again_below_a_rough_band_does_not_count(pid_image: ControllerImage) -> None:
    """Rough between 0.005 and 0.05 °/s, smooth below: the figure is the band's top, the speed
    down to which tracking stays smooth, and the ladder never reaches the smooth creep."""
    search, runner = _search(pid_image, lambda v: 0.005 < v < 0.05)
    assert search.lowest_deg_s == pytest.approx(0.05, rel=0.05)
    assert min(runner.speeds) > 0.005


def test_search_bounds(pid_image: ControllerImage) -> None:
    smooth, runner = _search(pid_image, lambda v: False)
    assert smooth.lowest_deg_s == 0.001 and "floor" in smooth.reason
    assert len(runner.speeds) == 5  # the ladder, top to floor
    rough, _ = _search(pid_image, lambda v: True)
    assert rough.lowest_deg_s is None and "not smooth even at 0.1" in rough.reason
    assert rough.tried[0.1] * ARCSEC > SMOOTH_LIMIT_RAD
