"""What the benchmarks run (their speed is measured by ``fcpid bench``, never asserted)."""

from __future__ import annotations

import pytest

from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.frames import DriveState
from protocol.image import FeatureFlag
from workbench.bench import (
    SQUARE_AMPLITUDE_RAD_S,
    SQUARE_HALF_PERIOD_TICKS,
    _enabled_network,
    c_engine_figures,
    drive_square_wave,
    flash_throughput,
    network_realtime_factor,
)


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


def test_the_flash_benchmark_flashes_a_signed_image(reference_params: ControllerParams) -> None:
    result = flash_throughput(reference_params, over_socketcand=False)
    full = build_controller_image(reference_params, lut_points=1025).to_bytes()
    assert result["image_bytes"] == len(full) + 108  # the 1025-point image and its trailer
    assert result["slot"] == "B" and result["bytes_per_s"] > 0


def test_the_c_engine_figures_cover_every_engine(reference_params: ControllerParams) -> None:
    figures = c_engine_figures(reference_params, 2000)
    assert "unavailable" not in figures, figures.get("unavailable")
    assert set(figures["ticks_per_s_per_call"]) == {"fcpid", "pid", "presliding"}
    assert figures["ticks_per_s_replay"] > 0
    assert set(figures["cosim"]) == {"c", "cortex-m4"}
    assert figures["network"]["realtime_factor"] > 0 and figures["network"]["frames"] > 0
    m4 = figures["cortex_m4"]
    assert 0 < m4["pid"]["mean"] < m4["fcpid"]["mean"] <= m4["fcpid"]["max"]
    assert m4["pid"]["mean"] < m4["presliding"]["mean"] <= m4["presliding"]["max"] <= 3000
    assert m4["ram_bytes"] > m4["stack_bytes"] > 0
