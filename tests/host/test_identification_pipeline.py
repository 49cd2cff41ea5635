"""host/identification/pipeline.py: commissioning written once, and nothing measured lost
when it fails."""

from __future__ import annotations

from dataclasses import replace

import pytest

from host.identification.pipeline import IdentificationError, commission, pid_baseline_image
from host.identification.result import Identification
from host.params import ControllerParams
from protocol.image import FeatureFlag


def _identified(f_max: float, f_k: float, error: str | None = None) -> Identification:
    friction = {"f_max": f_max, "f_k": f_k, "omega_s": 0.002, "m_v": 0.02}
    report = {"cw": friction, "ccw": friction, "f_yh": 0.99, "lambda_j": 0.05,
              "sim_time_s": 1.0, **({"error": error} if error else {})}
    return Identification.from_report(report)


def test_tune_then_identify_with_the_tuned_gains_then_the_identified_params(
        reference_params: ControllerParams) -> None:
    seen: list[float] = []

    def identify(tuned: ControllerParams) -> Identification:
        seen.append(tuned.kp)
        return _identified(0.3, 0.1)

    done = commission(reference_params, identify, lambda p: replace(p, kp=2.5),
                      truth={"axis": None})
    assert seen == [2.5] and done.tuned.kp == 2.5 and done.params.kp == 2.5
    assert done.params.cw.f_max == 0.3 and done.params.lambda_j == 0.05
    assert done.identification.report["truth"] == {"axis": None}
    assert done.image().coefficients.flags == int(reference_params.features)
    assert pid_baseline_image(done.tuned).coefficients.flags == int(FeatureFlag.pid_baseline())


def test_an_unidentified_friction_raises_with_the_measurement(
        reference_params: ControllerParams) -> None:
    with pytest.raises(IdentificationError, match="omega_s not identified") as caught:
        commission(reference_params, lambda tuned: _identified(0.3, 0.1, "omega_s not identified"))
    assert caught.value.result.report["cw"]["f_max"] == 0.3
    assert caught.value.tuned == reference_params


def test_figures_no_params_file_may_hold_are_a_failed_identification_not_a_crash(
        reference_params: ControllerParams) -> None:
    """A fit with f_k above f_max: the params check refuses it, and the report (kept on the
    exception for the files and partial.json) says why."""
    with pytest.raises(IdentificationError, match="make no valid params") as caught:
        commission(reference_params, lambda tuned: _identified(0.10, 0.12))
    result = caught.value.result
    assert result.error is not None and "f_k: 0.12 exceeds f_max 0.1" in result.error
    assert result.report["error"] == result.error and result.report["cw"]["f_k"] == 0.12
