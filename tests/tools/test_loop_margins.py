"""tools/loop_margins.py: the linear loop's step response is what the co-simulation does."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from host.image_builder import quantized_header
from host.observer_design import choose_observer_tuning
from host.params import ControllerParams, params_to_toml
from protocol.image import FeatureFlag
from tools.loop_margins import main, report

TUNED = {"kp": 3.418, "ki": 581.8, "kd": 0.01339, "t_f": 0.000392}
"""The reference axis's gains as ``fcpid tune`` finds them (docs/identification.md)."""


def _identified(reference_params: ControllerParams, tmp_path: Path) -> Path:
    """The reference params as identification writes them: tuned gains, the rule's pair."""
    p = replace(reference_params, **TUNED)
    tuning = choose_observer_tuning(p, quantized_header(p).scalings)
    p = replace(p, observer=replace(p.observer, process_noise=tuning.process_noise,
                                    derivative_scale=tuning.derivative_scale))
    path = tmp_path / "params.toml"
    path.write_text(params_to_toml(p.with_features(FeatureFlag.fcpid()), "test"))
    return path


def test_the_linear_step_is_the_co_simulation_s_within_two_points(reference_params, tmp_path
                                                                  ) -> None:
    doc = report(str(_identified(reference_params, tmp_path)), None)
    assert doc["pid"]["stable"] and doc["pid"]["phase_margin_deg"] > 45.0
    for row in doc["observer_loop"]:
        assert row["stable"] and row["radius_sliding"] < 1.0 and row["radius_stuck"] < 1.0
        assert row["cosim_step_overshoot_pct"] == pytest.approx(
            row["linear_step_overshoot_same_pct"], abs=2.0), row["case"]
    exact, low, high = doc["observer_loop"]
    # a heavier axis than the model overshoots more, a lighter one less
    assert low["cosim_step_overshoot_pct"] > exact["cosim_step_overshoot_pct"] \
        > high["cosim_step_overshoot_pct"]


def test_the_tool_prints_and_writes_its_report(reference_params, tmp_path, capsys) -> None:
    out = tmp_path / "margins.json"
    assert main([str(_identified(reference_params, tmp_path)), "--json", str(out)]) == 0
    assert "PID alone: gain margin" in capsys.readouterr().out
    assert out.read_text().startswith("{")
