"""Spread of the Exp. 1 and Exp. 3 figures over noise seeds: every controller and the oracle.

    python tools/seed_spread.py out/demo/params.toml [--platform FILE] [--seeds 10]

One demo run is one noise sample; this runs the same image through the drive's sequencer code
on the lockstep co-simulation (``tools/cosim_runner.py``) for several seeds.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_sim.platform.config import load_platform  # noqa: E402
from host import experiments as ex  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.params import load_params  # noqa: E402
from host.study import CONTROLLERS, ORACLE, controller_setup  # noqa: E402
from tools.cosim_runner import CosimSequenceRunner  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("params", help="params TOML (e.g. the demo's out/demo/params.toml)")
    parser.add_argument("--platform", help="platform TOML (default: the reference platform)")
    parser.add_argument("--seeds", type=int, default=10, help="how many seeds (100, 200, …)")
    args = parser.parse_args()
    platform = load_platform(args.platform)
    params = load_params(args.params)
    for name in (*CONTROLLERS, ORACLE):
        features, oracle = controller_setup(name)
        image = build_controller_image(params.with_features(features))
        scalings = image.header.scalings
        rows = []
        for k in range(1, args.seeds + 1):
            runner = CosimSequenceRunner(image, platform, seed=100 * k, oracle=oracle)
            square, _ = ex.square_wave(runner, scalings)
            iso = ex.isolation(runner, scalings, platform.base.frequency_hz)
            rows.append((math.degrees(square.steady_state_error_rad_s), square.response_time_s,
                         square.overshoot_pct, iso.isolation_db))
        for label, values in (
                ("Exp. 1 error °/s", [r[0] for r in rows]),
                ("Exp. 1 response ms", [r[1] * 1e3 if r[1] is not None else math.inf
                                        for r in rows]),
                ("Exp. 1 overshoot %", [r[2] for r in rows]),
                ("Exp. 3 isolation dB", [r[3] for r in rows])):
            text = ", ".join("never" if math.isinf(v) else f"{v:.4g}" for v in values)
            print(f"{name:16s} {label:20s} {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
