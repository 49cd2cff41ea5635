"""What runs on the workers, pure functions of their arguments: a plant's image, one case."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from firmware_sim.platform.config import PlatformConfig
from host.identification.pipeline import commission, pid_baseline_image
from host.image_builder import build_controller_image, quantized_header
from host.observer_design import with_observer_tuning
from host.params import ControllerParams, params_from_mapping
from protocol.image import parse_image
from protocol.tomlschema import (
    parse_toml_text,
)
from workbench.campaigns.model import FIGURE_COLUMNS, Case, ImageSpec
from workbench.cosim_runner import CosimSequenceRunner, identify_on_cosim
from workbench.cosim_tuning import ziegler_nichols
from workbench.platform_truth import friction_truth
from workbench.study import Plan, controller_setup, run_experiment


def prepare_image(image: ImageSpec, platform: PlatformConfig) -> dict[str, Any]:
    """The image the cases of ``platform`` run: {"image": bytes, "info": {...}} or
    {"error": text}. Never raises: a failure is the cases' result."""
    start = time.monotonic()
    try:
        if image.image_bytes:
            return {"image": image.image_bytes, "info": {"source": image.params_origin}}
        params = params_from_mapping(parse_toml_text(image.params_text, image.params_origin))
        info: dict[str, Any] = {"source": image.params_origin}
        tune = (lambda p: ziegler_nichols(p, platform).params) if image.tune else None
        if image.identify:
            commissioned = commission(params, lambda tuned: identify_on_cosim(
                pid_baseline_image(tuned), platform, image.identification,
                image.identify_seed), tune)
            params, report = commissioned.params, commissioned.identification
            if image.tune:
                info["tuned"] = _tuned_gains(params)
            truth = friction_truth(platform)
            info["identified"] = {d: {k: getattr(report.friction(d), k) for k in (
                "f_max", "f_k", "omega_s", "m_v")} for d in truth}
            info["truth"] = truth
            info["identification_sim_time_s"] = report.report["sim_time_s"]
        elif tune is not None:
            params = tune(params)
            info["tuned"] = _tuned_gains(params)
            # without identification, the observer is tuned on the params' own axis figures
            params, info["observer"] = with_observer_tuning(
                params, quantized_header(params).scalings)
        data = build_controller_image(params).to_bytes()
        info["elapsed_s"] = time.monotonic() - start
        return {"image": data, "info": info}
    except Exception as exc:  # any failure is this plant's result, recorded, never fatal
        return {"error": f"image: {type(exc).__name__}: {exc}"}


def _tuned_gains(params: ControllerParams) -> dict[str, float]:
    """The speed loop's tuned figures a case's image records."""
    return {"kp": params.kp, "ki": params.ki, "kd": params.kd, "kpos": params.kpos,
            "loop_bandwidth_hz": params.loop_bandwidth_hz}


def run_case(case: Case, platform: PlatformConfig, prepared: dict[str, Any],
             experiments: tuple[str, ...], plan: Plan) -> dict[str, Any]:
    """One case: the experiments in order on a co-simulation of ``platform`` running the
    prepared image with ``case.controller``'s flags, seeded from ``case.seed``. Returns
    {"figures": {column: value}, "sim_time_s"} or {"error": text}; never raises."""
    if "error" in prepared:
        return {"error": prepared["error"]}
    try:
        features, oracle = controller_setup(case.controller)
        image = parse_image(prepared["image"])
        image = replace(image, coefficients=replace(image.coefficients, flags=int(features)),
                        _encoded=b"")
        runner = CosimSequenceRunner(image, platform, seed=case.seed, oracle=oracle)
        plan = replace(plan, isolation_base_hz=platform.base.frequency_hz)
        scalings = image.header.scalings
        figures: dict[str, Any] = {}
        for experiment in experiments:
            doc, _ = run_experiment(experiment, runner, scalings, plan)
            for key in FIGURE_COLUMNS[experiment]:
                figures[f"{experiment}.{key}"] = doc.get(key)
        return {"figures": figures, "sim_time_s": runner.sim_ticks * runner.period_s}
    except Exception as exc:  # a failing case is recorded with its error, never fatal
        return {"error": f"{type(exc).__name__}: {exc}"}

