"""The speed loop's stability with and without the friction observer, shown two ways.

    python tools/loop_margins.py PARAMS [--platform FILE] [--json FILE]

1. The float design model (host/observer_loop.py): gain and phase margins of the loop
   broken at the torque command, for the PID alone and for the ``fcpid-observer`` preset with
   the model's inertia exact, 30 % below and 30 % above the axis's; and the closed loop's
   spectral radius sliding and stuck in the pre-sliding spring, with the axis off the model
   and with the model off the axis (what the observer's rule, ``choose_observer_tuning``,
   looks at).
2. The check in the co-simulation: a small speed step while sliding fast (0.30 to 0.33 rad/s,
   far above any Stribeck speed, where friction is nearly f_k + m_v·w), the observer image
   on the platform, its gyro speed's overshoot against the linear model's step response of
   the same loop (the model without friction's viscous part and without the gyro's noise);
   for the inertia errors, the image's model inertia is put off the platform's by as much.

PARAMS is a params TOML as ``fcpid identify`` writes it (its ``[observer]`` holds the measured
inertia and gyro lag and the rule's process noise and derivative share).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from firmware_sim.platform.config import load_platform  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.observer_design import INERTIA_ERROR  # noqa: E402
from host.observer_loop import loop_margins, model_off_axis, spectral_radius, step_overshoot  # noqa: E402
from host.params import ControllerParams, load_params  # noqa: E402
from protocol.image import FEATURE_PRESETS  # noqa: E402
from protocol.modes import ControlMode  # noqa: E402
from protocol.uds import SegmentSpec  # noqa: E402
from workbench.cosim_runner import CosimSequenceRunner  # noqa: E402

STEP_FROM_RAD_S = 0.30
STEP_TO_RAD_S = 0.33
"""The co-simulation's check: a 10 % speed step while sliding fast."""
SETTLE_S = 0.4
STEP_S = 0.3


def cosim_step_overshoot(params: ControllerParams, platform_path: str | None,
                         seed: int = 1) -> float:
    """Overshoot (fraction of the step) of the gyro's speed after the 0.30 -> 0.33 rad/s step
    with the observer preset's image on the co-simulation."""
    image = build_controller_image(params)
    s = image.header.scalings
    speed = int(ControlMode.SPEED)
    segments = [SegmentSpec(speed, s.ticks(SETTLE_S), s.speed_to_q31(STEP_FROM_RAD_S)),
                SegmentSpec(speed, s.ticks(STEP_S), s.speed_to_q31(STEP_TO_RAD_S))]
    run = CosimSequenceRunner(image, load_platform(platform_path), seed=seed).run(segments)
    after = run.measured_rad_s[s.ticks(SETTLE_S):]
    step = STEP_TO_RAD_S - STEP_FROM_RAD_S
    return float(np.max(after) - STEP_TO_RAD_S) / step


def report(params_path: str, platform_path: str | None) -> dict:
    """The margins, radii and the step check as a JSON-ready document."""
    base = load_params(params_path)
    observed = base.with_features(FEATURE_PRESETS["fcpid-observer"])
    s = build_controller_image(observed).header.scalings
    pid = loop_margins(base.with_features(FEATURE_PRESETS["pid"]), s, observer=False)
    rows = []
    error = INERTIA_ERROR
    for label, scale in (("model's inertia exact", 1.0),
                         (f"model {error:.0%} below the axis", 1.0 / (1.0 - error)),
                         (f"model {error:.0%} above the axis", 1.0 / (1.0 + error))):
        m = loop_margins(observed, s, True, None, scale)
        q = observed.observer.process_noise
        rows.append({
            "case": label, "gain_margin_db": m.gain_margin_db,
            "phase_margin_deg": m.phase_margin_deg, "crossover_hz": m.crossover_hz,
            "stable": m.stable,
            "radius_sliding": spectral_radius(observed, s, q, scale),
            "radius_stuck": max(spectral_radius(observed, s, q, scale, k) for k in
                                (observed.presliding_stiffness_cw,
                                 observed.presliding_stiffness_ccw)),
            # the rule's other check: the model's inertia off the axis's, its gain designed
            # for the wrong inertia (what the co-simulation rows below run)
            "radius_model_off": max(spectral_radius(model_off_axis(observed, scale), s, q,
                                                    scale, k)
                                    for k in (0.0, observed.presliding_stiffness_cw,
                                              observed.presliding_stiffness_ccw)),
            "linear_step_overshoot_pct": 100.0 * step_overshoot(observed, s, scale)})
        # the same error in the co-simulation: the image's model inertia off the axis's
        off = model_off_axis(observed, scale)
        rows[-1]["cosim_step_overshoot_pct"] = 100.0 * cosim_step_overshoot(off, platform_path)
        rows[-1]["linear_step_overshoot_same_pct"] = 100.0 * step_overshoot(off, s, scale)
    return {
        "params": params_path,
        "observer": {"process_noise": observed.observer.process_noise,
                     "derivative_scale": observed.observer.derivative_scale},
        "pid": {"gain_margin_db": pid.gain_margin_db, "phase_margin_deg": pid.phase_margin_deg,
                "crossover_hz": pid.crossover_hz, "stable": pid.stable},
        "observer_loop": rows,
        "cosim_step": {"from_rad_s": STEP_FROM_RAD_S, "to_rad_s": STEP_TO_RAD_S},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("params", help="params TOML (as fcpid identify writes it)")
    ap.add_argument("--platform", help="platform TOML for the co-simulation's check")
    ap.add_argument("--json", help="also write the report here")
    args = ap.parse_args(argv)
    doc = report(args.params, args.platform)
    p = doc["pid"]
    print(f"PID alone: gain margin {p['gain_margin_db']:.1f} dB, phase margin "
          f"{p['phase_margin_deg']:.1f}° at {p['crossover_hz']:.0f} Hz")
    o = doc["observer"]
    print(f"with the observer (process noise {o['process_noise']:g}, "
          f"{o['derivative_scale']:g} of kd):")
    for r in doc["observer_loop"]:
        print(f"  {r['case']:<28} {r['gain_margin_db']:4.1f} dB {r['phase_margin_deg']:5.1f}° at "
              f"{r['crossover_hz']:3.0f} Hz; radius sliding {r['radius_sliding']:.3f}, stuck "
              f"{r['radius_stuck']:.3f}, model off {r['radius_model_off']:.3f}; step overshoot "
              f"{r['linear_step_overshoot_pct']:.1f} %"
              + ("" if r["stable"] else " UNSTABLE"))
    c = doc["cosim_step"]
    print(f"the check, a {c['from_rad_s']} -> {c['to_rad_s']} rad/s step sliding:")
    for r in doc["observer_loop"]:
        print(f"  {r['case']:<28} co-simulation {r['cosim_step_overshoot_pct']:5.1f} %, linear "
              f"model {r['linear_step_overshoot_same_pct']:5.1f} %")
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 0 if all(r["stable"] and math.isfinite(r["cosim_step_overshoot_pct"])
                    for r in doc["observer_loop"]) else 1


if __name__ == "__main__":
    sys.exit(main())
