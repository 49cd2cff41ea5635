"""Spread of the Exp. 1 and Exp. 3 figures over noise seeds: every controller and the oracle.

    python tools/seed_spread.py out/demo/params.toml [--platform FILE] [--seeds 10]
        [--workers N] [--out DIR]

One demo run is one noise sample. This is a one-plant campaign (``fcpid campaign``,
workbench/campaigns/): the image built from the params as they are (no tuning: a demo's
params.toml already holds its tuned gains), every controller and the oracle, seeds 100, 200, …
(each case's Exp. 1 runs on its seed and Exp. 3 on the next), on a local Dask cluster. It
prints each figure seed by seed; the campaign's report and table go to ``--out``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from workbench.campaigns.report import metric_value  # noqa: E402
from workbench.campaigns.run import dask_client, local_workers, run_campaign, write_results  # noqa: E402
from workbench.campaigns.spec import parse_spec  # noqa: E402
from workbench.study import CONTROLLERS, ORACLE  # noqa: E402

FIGURES = (("square", "steady_state_error_deg_s", "Exp. 1 error °/s"),
           ("square", "response_time_ms", "Exp. 1 response ms"),
           ("square", "overshoot_pct", "Exp. 1 overshoot %"),
           ("isolation", "isolation_db", "Exp. 3 isolation dB"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("params", help="params TOML (e.g. the demo's out/demo/params.toml)")
    parser.add_argument("--platform", help="platform TOML (default: the reference platform)")
    parser.add_argument("--seeds", type=int, default=10, help="how many seeds (100, 200, …)")
    parser.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    parser.add_argument("--out", default="seed-spread-out", help="the campaign's directory")
    args = parser.parse_args()
    doc = {"campaign": {"name": "seed spread", "controllers": [*CONTROLLERS, ORACLE],
                        "experiments": ["square", "isolation"],
                        "seeds": [100 * k for k in range(1, args.seeds + 1)]},
           "image": {"params": str(Path(args.params).resolve()), "tune": False},
           "plants": {"platforms": [str(Path(args.platform).resolve()) if args.platform
                                    else "reference"]}}
    spec = parse_spec(doc, "seed_spread", Path.cwd())
    outcome = run_campaign(spec, Path(args.out), lambda: dask_client(args.workers))
    write_results(spec, outcome, Path(args.out),
                  local_workers(args.workers))
    rows = [outcome.rows[i] for i in sorted(outcome.rows)]
    for name in spec.controllers:
        own = [r for r in rows if r["controller"] == name]
        for experiment, key, label in FIGURES:
            values = [math.nan if r["error"] else metric_value(r, experiment, key) for r in own]
            text = ", ".join("never" if math.isinf(v) else f"{v:.4g}" for v in values)
            print(f"{name:16s} {label:20s} {text}")
        for r in own:
            if r["error"]:
                print(f"{name:16s} seed {r['seed']}: {r['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
