"""Calibrate and report the reference platform against the paper's PID figures.

    python tools/calibrate.py [--platform FILE] [--rule classic] [--json FILE]
    python tools/calibrate.py --search [--json FILE]

Procedure (ARCHITECTURE.md §6): the friction is Table 1 and is never touched. For a platform,
the gains come from critical proportioning on that platform (host/tuning.py), and then the
**PID baseline** runs the paper's three experiments. ``--search`` evaluates a documented grid
of the *unknown* plant parameters (gyro bandwidth and delay, pre-sliding stiffness) and ranks
them by distance to the paper's PID figures only. FCPID figures are printed as the prediction
and play no part in the ranking. The figures are printed beside the paper's as Markdown;
``--json`` also writes every figure (the ramp profile, the identification sweep's steadiness).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_sim.platform.config import (  # noqa: E402
    load_platform,
    platform_from_mapping,
)
from host.design import m_dyna_slope  # noqa: E402
from host.experiments import (  # noqa: E402
    RAMP_SEARCH_DEG_S,
    SPEED,
    SQUARE_AMPLITUDE_DEG_S,
    isolation,
    lowest_smooth_speed,
    ramp,
    square_wave,
)
from host.identify import (  # noqa: E402
    IdentifyOptions,
    constant_speed_sweep,
    fit_direction,
)
from host.identify_report import friction_truth  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.jsonio import json_safe  # noqa: E402
from host.metrics import ARCSEC, RESPONSE_BAND_RAD_S, SMOOTH_LIMIT_RAD  # noqa: E402
from host.params import REFERENCE_PARAMS, load_params  # noqa: E402
from host.tuning import DEFAULT_RULE, ziegler_nichols  # noqa: E402
from protocol.image import FeatureFlag, FrictionParams  # noqa: E402
from protocol.tomlschema import ConfigError  # noqa: E402
from protocol.uds import SegmentSpec  # noqa: E402
from tools.cosim_runner import CosimSequenceRunner  # noqa: E402

PAPER_PID = {"lowest_smooth_speed_deg_s": 0.0328, "isolation_db": -38.1}
PAPER_FCPID = {"steady_state_error_deg_s": 0.05, "response_time_ms": 15.0,
               "lowest_smooth_speed_deg_s": 0.0043, "isolation_db": -44.7}
OSCILLATING_ERROR = 5.0
"""Square-wave error, in amplitudes, above which a tuned PID counts as oscillating."""
PROFILE_SPEEDS_DEG_S = tuple(float(v) for v in np.geomspace(0.001, 0.3, 10))

SEARCH_GRID = {
    "gyro.bandwidth_hz": (100.0, 60.0, 40.0, 30.0),
    "gyro.delay_samples": (0, 1, 2, 3),
    "presliding.stiffness_nm_per_rad": (1.5e3, 1.5e4),
}
"""Unknown plant parameters searched: the gyro's output lag, which sets the loop's softness,
and the bristle stiffness; everything else stays at the reference defaults. Structural modes
and heavier payloads were tried before (docs/calibration.md)."""


STABILITY_GRID_RAD_S = np.geomspace(1e-6, 1.0, 6001)
"""Speeds at which eq 7's slope is compared with the loop's damping (rad/s)."""


def _edge(friction: FrictionParams, kp: float, stable: float, unstable: float) -> float:
    """The speed between ``stable`` and ``unstable`` where kp + slope changes sign (rad/s)."""
    for _ in range(60):
        mid = math.sqrt(stable * unstable)
        if kp + m_dyna_slope(friction, mid) < 0.0:
            unstable = mid
        else:
            stable = mid
    return math.sqrt(stable * unstable)


def sliding_stability(platform, kp: float) -> dict:
    """Linear stability of steady sliding under the speed loop's damping ``kp`` (N·m·s/rad).

    Near steady sliding at speed v, J·dδω/dt = -(kp + slope(v))·δω + (integral terms), where
    slope is d|friction|/d|ω| of the platform's Stribeck curve (eq 7, drift applied): sliding is
    unstable wherever the curve falls faster than kp. Per direction: that band (°/s, None when
    kp damps the whole curve), the damping that smooth sliding from the paper's lowest smooth
    speed upwards would need, and whether Exp. 1's ±0.2 °/s level lies in the band. Bristle
    memory (a soft pre-sliding spring) can still stabilise speeds inside the band; outside it
    no loop of this damping stick-slips by this mechanism."""
    paper_lss = math.radians(PAPER_PID["lowest_smooth_speed_deg_s"])
    square = math.radians(SQUARE_AMPLITUDE_DEG_S)
    out: dict = {"kp_nms_per_rad": kp}
    for direction, values in friction_truth(platform).items():
        friction = FrictionParams(**values)
        grid = STABILITY_GRID_RAD_S
        slope = np.array([m_dyna_slope(friction, float(v)) for v in grid])
        unstable = np.nonzero(kp + slope < 0.0)[0]
        band = None
        if len(unstable):
            i, j = int(unstable[0]), int(unstable[-1])
            band = [math.degrees(_edge(friction, kp, grid[max(i - 1, 0)], grid[i])),
                    math.degrees(_edge(friction, kp, grid[min(j + 1, len(grid) - 1)],
                                       grid[j]))]
        out[direction] = {
            "unstable_deg_s": band,
            "kp_needed_above_paper_lss": max(0.0, -float(np.min(slope[grid >= paper_lss]))),
            "square_level_unstable": bool(kp + m_dyna_slope(friction, square) < 0.0),
        }
    return out


CONSTANT_SPEEDS_DEG_S = (0.1, SQUARE_AMPLITUDE_DEG_S, 0.3)
"""Constant speeds held to see whether the loop slides steadily there (°/s): Exp. 1's level and
one on either side."""
CONSTANT_HOLD_S, CONSTANT_SETTLE_S, CONSTANT_RUNS = 3.0, 1.0, 3


def constant_speed_holds(runner: CosimSequenceRunner, scalings) -> dict:
    """Each constant speed held CONSTANT_RUNS times per direction (a new noise seed each): how
    many runs end in an oscillation, |measured - reference| beyond Exp. 1's ±0.05 °/s band
    after CONSTANT_SETTLE_S, and the worst error (°/s). Steady sliding and a limit cycle can
    both be stable at one speed; which one a run ends in depends on its start."""
    hold, settle = (scalings.ticks(s) for s in (CONSTANT_HOLD_S, CONSTANT_SETTLE_S))
    out: dict = {}
    for direction, sign in (("cw", 1), ("ccw", -1)):
        out[direction] = {}
        for v in CONSTANT_SPEEDS_DEG_S:
            reference = scalings.speed_to_q31(sign * math.radians(v))
            errors = []
            for _ in range(CONSTANT_RUNS):
                run = runner.run([SegmentSpec(SPEED, hold, reference)])
                error = run.measured_rad_s[settle:] - run.reference_rad_s[settle:]
                errors.append(float(np.max(np.abs(error))))
            out[direction][f"{v:g}"] = {
                "oscillating_runs": sum(e > RESPONSE_BAND_RAD_S for e in errors),
                "runs": CONSTANT_RUNS, "max_error_deg_s": math.degrees(max(errors))}
    return out


def evaluate(platform, rule: str = DEFAULT_RULE, profile: bool = True) -> dict:
    """Tune on ``platform``, then run both controllers through the three experiments."""
    params = load_params(REFERENCE_PARAMS)
    tuning = ziegler_nichols(params, platform, rule)
    out: dict = {"tuning": {"rule": rule, "speed_ku": tuning.speed.gain,
                            "speed_tu_s": tuning.speed.period_s,
                            "position_ku": tuning.position.gain,
                            "kp": tuning.params.kp, "ki": tuning.params.ki,
                            "kd": tuning.params.kd, "kpos": tuning.params.kpos},
                           "sliding_stability": sliding_stability(platform, tuning.params.kp)}
    for name, features in (("pid", FeatureFlag.pid_baseline()), ("fcpid", FeatureFlag.fcpid())):
        image = build_controller_image(tuning.params.with_features(features))
        runner = CosimSequenceRunner(image, platform, seed=platform.seed)
        scal = image.header.scalings
        sq, _ = square_wave(runner, scal)
        search = lowest_smooth_speed(runner, scal)
        iso = isolation(runner, scal, platform.base.frequency_hz)
        entry = {"square": sq.as_json(), "lowest_smooth_speed_deg_s": search.lowest_deg_s,
                 "isolation_db": iso.isolation_db,
                 "isolation_max_error_deg": math.degrees(iso.max_error_rad)}
        if search.reason:
            entry["lowest_smooth_speed_reason"] = search.reason
        if profile:
            errors = {v: ramp(runner, scal, math.radians(v)).max_error_rad
                      for v in PROFILE_SPEEDS_DEG_S}
            entry["ramp_max_error_arcsec"] = {f"{v:.4g}": e / ARCSEC for v, e in errors.items()}
            entry["ramp_rough_deg_s"] = [v for v, e in errors.items() if e > SMOOTH_LIMIT_RAD]
        if profile:
            entry["constant_speed"] = constant_speed_holds(runner, scal)
        if name == "pid":
            entry["identification_sweep"] = sweep_steadiness(runner, scal, platform)
        out[name] = entry
    return out


def sweep_steadiness(runner: CosimSequenceRunner, scalings, platform) -> dict:
    """Can ``fcpid identify`` measure the Stribeck region on this plant? Its own constant-speed
    sweep, run on the factory PID in the co-simulation: the Stribeck-region speeds where the
    loop slid steadily, per direction, and the omega_s identification's own fit makes of the
    sweep (with the true f_max standing in for the breakaway test): its error against the
    truth in %, or None when it finds no steady point on the curve's rise."""
    options = IdentifyOptions()
    points = constant_speed_sweep(runner.run, scalings, options)["points"]
    region = set(options.stribeck_speeds_rad_s)
    steady = {d: [p["reference_rad_s"] for p in pts if p["reference_rad_s"] in region
                  and p["steady"]] for d, pts in points.items()}
    truth = friction_truth(platform)
    omega_s_error = {}
    for direction, pts in points.items():
        friction, _ = fit_direction(pts, {"f_max": truth[direction]["f_max"]}, options)
        omega_s_error[direction] = (None if friction["omega_s"] is None else
                                    (friction["omega_s"] / truth[direction]["omega_s"] - 1)
                                    * 100.0)
    return {"stribeck_speeds_rad_s": sorted(region), "steady_rad_s": steady,
            "steady_points": sum(len(v) for v in steady.values()),
            "of": 2 * len(region), "omega_s_error_pct": omega_s_error}


def pid_distance(result: dict) -> float:
    """Distance of the PID figures to the paper's, in units of the issue's tolerances.

    A lowest smooth speed outside the search range counts as its bound (≤ the floor, or
    > the ceiling). A PID baseline whose square-wave error exceeds five times the amplitude
    is disqualified (infinite distance): that tuning oscillates, while the paper's PID crawls
    and spikes."""
    pid = result["pid"]
    if pid["square"]["steady_state_error_deg_s"] > OSCILLATING_ERROR * SQUARE_AMPLITUDE_DEG_S:
        return math.inf
    d_iso = abs(pid["isolation_db"] - PAPER_PID["isolation_db"]) / 2.0
    lss = pid["lowest_smooth_speed_deg_s"]
    if lss is None:
        lss = RAMP_SEARCH_DEG_S[1]  # not smooth even at the ceiling
    d_lss = abs(math.log(lss / PAPER_PID["lowest_smooth_speed_deg_s"])) / math.log(1.25)
    return math.hypot(d_iso, d_lss)


def _nest(flat: dict[str, float]) -> dict:
    doc: dict = {}
    for key, value in flat.items():
        section, name = key.rsplit(".", 1)
        doc.setdefault(section, {})[name] = value
    return doc


def search(rule: str) -> list[dict]:
    """Evaluate every grid point; returns them ranked by PID distance."""
    rows = []
    names = list(SEARCH_GRID)
    for values in itertools.product(*SEARCH_GRID.values()):
        flat = dict(zip(names, values, strict=True))
        if flat["presliding.stiffness_nm_per_rad"] < 5e3:
            flat["presliding.damping_nms_per_rad"] = 3.0
        try:
            platform = platform_from_mapping(_nest(flat))
            result = evaluate(platform, rule, profile=False)
        except (ConfigError, RuntimeError) as exc:
            print(f"skip {flat}: {exc}", file=sys.stderr)
            continue
        row = {"overrides": flat, "pid_distance": pid_distance(result), **result}
        rows.append(row)
        pid = result["pid"]
        print(f"{pid_distance(result):6.2f}  {flat}  PID lss {pid['lowest_smooth_speed_deg_s']}"
              f"  iso {pid['isolation_db']:.1f} dB", file=sys.stderr)
    rows.sort(key=lambda r: r["pid_distance"])
    return rows


def _speed(entry: dict) -> str:
    lss = entry["lowest_smooth_speed_deg_s"]
    if lss is None:
        return f"> {RAMP_SEARCH_DEG_S[1]:g} °/s"
    return f"≤ {lss:g} °/s" if lss <= RAMP_SEARCH_DEG_S[0] else f"{lss:.3g} °/s"


def _square(entry: dict) -> str:
    sq = entry["square"]
    return f"{sq['steady_state_error_deg_s']:.3g} °/s / {sq['overshoot_pct'] or 0:.0f} %"


def _omega_s(sweep: dict) -> str:
    errors = sweep["omega_s_error_pct"]
    return " / ".join("not identified" if errors[d] is None else f"{errors[d]:+.0f} %"
                      for d in ("cw", "ccw"))


def summary(document: dict) -> str:
    """The figures beside the paper's, as Markdown (the JSON holds everything)."""
    if "ranked" in document:
        lines = ["| plant | PID isolation | PID lowest smooth speed | PID square error / "
                 "overshoot | steady sweep points | ω_s from the sweep | distance |",
                 "|---|---|---|---|---|---|---|"]
        for row in document["ranked"]:
            pid = row["pid"]
            plant = ", ".join(f"{k} {v:g}" for k, v in row["overrides"].items())
            sweep = pid["identification_sweep"]
            lines.append(f"| {plant} | {pid['isolation_db']:.1f} dB | {_speed(pid)} | "
                         f"{_square(pid)} | {sweep['steady_points']}/{sweep['of']} | "
                         f"{_omega_s(sweep)} | {row['pid_distance']:.1f} |")
        return "\n".join(lines)
    t, pid, fcpid = document["tuning"], document["pid"], document["fcpid"]
    sweep = pid["identification_sweep"]
    return "\n".join([
        f"{document['platform']}: K_u {t['speed_ku']:.3g} N·m/(rad/s), T_u "
        f"{t['speed_tu_s'] * 1e3:.3g} ms; Kp {t['kp']:.3g}, Ki {t['ki']:.4g}, Kd {t['kd']:.3g}, "
        f"kpos {t['kpos']:.3g} /s; {sweep['steady_points']} of {sweep['of']} Stribeck-region "
        f"sweep points steady; omega_s from the sweep {_omega_s(sweep)}",
        "",
        "| figure | PID | paper PID | FCPID (prediction) | paper FCPID |",
        "|---|---|---|---|---|",
        f"| isolation | {pid['isolation_db']:.1f} dB | {PAPER_PID['isolation_db']} dB | "
        f"{fcpid['isolation_db']:.1f} dB | {PAPER_FCPID['isolation_db']} dB |",
        f"| lowest smooth speed | {_speed(pid)} | {PAPER_PID['lowest_smooth_speed_deg_s']} °/s | "
        f"{_speed(fcpid)} | {PAPER_FCPID['lowest_smooth_speed_deg_s']} °/s |",
        f"| square: error / overshoot | {_square(pid)} | crawl, large | {_square(fcpid)} | "
        f"≤ {PAPER_FCPID['steady_state_error_deg_s']} °/s, no big overshoot |",
        *([_constant(pid, fcpid)] if "constant_speed" in pid else []),
        "",
        _stability(document["sliding_stability"]),
        "",
        f"distance to the paper's PID figures: {document['pid_distance']:.1f}",
    ])


def _constant(pid: dict, fcpid: dict) -> str:
    """The constant-speed holds as a table row: oscillating runs cw/ccw at each speed."""
    def cell(entry: dict) -> str:
        holds = entry["constant_speed"]
        return " · ".join(f"{v}: {holds['cw'][v]['oscillating_runs']}/"
                          f"{holds['ccw'][v]['oscillating_runs']}" for v in holds["cw"])
    runs = pid["constant_speed"]["cw"][f"{SQUARE_AMPLITUDE_DEG_S:g}"]["runs"]
    return (f"| held at °/s: runs of {runs} oscillating cw/ccw | {cell(pid)} | — | "
            f"{cell(fcpid)} | within ±0.05 °/s at 0.2 (Exp. 1) |")


def _stability(stability: dict) -> str:
    """One sentence per direction on the linear stability of steady sliding."""
    kp = stability["kp_nms_per_rad"]
    parts = []
    for direction in ("cw", "ccw"):
        d = stability[direction]
        band = d["unstable_deg_s"]
        where = ("stable at every speed" if band is None
                 else f"linearly unstable at {band[0]:.2g}–{band[1]:.2g} °/s")
        level = "inside" if d["square_level_unstable"] else "outside"
        parts.append(f"{direction}: {where} (Exp. 1's {SQUARE_AMPLITUDE_DEG_S} °/s {level}); "
                     f"smooth from {PAPER_PID['lowest_smooth_speed_deg_s']} °/s up needs Kp ≥ "
                     f"{d['kp_needed_above_paper_lss']:.3g}")
    return f"steady sliding under Kp {kp:.3g} N·m·s/rad — " + "; ".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", help="platform TOML (default: the reference platform)")
    parser.add_argument("--rule", default=DEFAULT_RULE, help="ZN rule (see host/tuning.py RULES)")
    parser.add_argument("--search", action="store_true", help="rank the SEARCH_GRID plants")
    parser.add_argument("--json", type=Path, help="also write every figure as JSON")
    args = parser.parse_args()
    try:
        if args.search:
            document: dict = {"grid": {k: list(v) for k, v in SEARCH_GRID.items()},
                              "ranked": search(args.rule)}
        else:
            platform = load_platform(args.platform)
            document = {"platform": args.platform or "reference",
                        "axis": asdict(platform.axis), "presliding": asdict(platform.presliding),
                        **evaluate(platform, args.rule),
                        "paper": {"pid": PAPER_PID, "fcpid": PAPER_FCPID}}
            document["pid_distance"] = pid_distance(document)
    except (ConfigError, OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        args.json.write_text(json.dumps(json_safe(document), indent=2, allow_nan=False) + "\n")
    print(summary(document))
    return 0


if __name__ == "__main__":
    sys.exit(main())
