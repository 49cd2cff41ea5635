"""What the benchmarks run (their speed is measured by ``fcpid bench``, never asserted)."""

from __future__ import annotations

import pytest

from host.bench import (
    SQUARE_AMPLITUDE_RAD_S,
    SQUARE_HALF_PERIOD_TICKS,
    _enabled_network,
    drive_square_wave,
    network_realtime_factor,
)
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.frames import DriveState
from protocol.image import FeatureFlag


def test_the_network_benchmark_runs_the_control_law(reference_params: ControllerParams
                                                    ) -> None:
    image = build_controller_image(reference_params.with_features(FeatureFlag.fcpid()))
    s = image.header.scalings
    net = _enabled_network(image)
    drive, plant = net.drives[1], net.platform.axes[1]
    assert drive.state == DriveState.OPERATION_ENABLED
    drive_square_wave(net, SQUARE_HALF_PERIOD_TICKS + 40)  # into the second half-period
    assert s.speed_from_q31(drive.controller.r_q31) == pytest.approx(-SQUARE_AMPLITUDE_RAD_S,
                                                                      rel=1e-6)
    assert drive.controller.cmd_q15 != 0 and plant.w_m != 0  # the loop drives the axis
    assert drive.counters.missed_sensor == 0
    figures = network_realtime_factor(reference_params, 400)
    assert figures["ticks"] == 400 and figures["frames"] >= 400 * 3  # SYNC, sensor, actuator
    assert figures["realtime_factor"] > 0 and figures["idle_realtime_factor"] > 0
