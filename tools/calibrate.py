"""Calibrate the reference platform: the owner's targets in their order of priority.

    python tools/calibrate.py [--platform FILE] [--rule classic] [--json FILE]
    python tools/calibrate.py --search [--workers N] [--json FILE]

Procedure (docs/calibration.md): the steady-state friction is Table 1's eq 7 and breakaway is
f_max; only the plant's unknowns are chosen. For a platform, the gains come from critical
proportioning on that platform (host/tuning.py); then, in the co-simulation, the targets are
judged in this order when they cannot all be met:

1. identification: the sweep of ``fcpid identify`` (its own code, on the factory PID) gives
   f_k and m_v within 5 % and omega_s within 25 % of the truth, both directions;
2. the **oracle** compensation (the plant's own friction of the previous period added to the
   PID command, the bound for any compensator) reaches the paper's FCPID Exp. 1 figures:
   steady-state error <= 0.05 °/s, response <= 20 ms, overshoot <= 30 %;
3. the PID baseline crawls in Exp. 1: error >= 0.1 °/s and overshoot >= 20 %;
4. PID isolation in Exp. 3 is -38.1 ± 2 dB, or as close as (1)-(3) allow;
5. PID ramps are smooth (<= 10") at 0.0328, 0.05 and 0.1 °/s.

``--search`` evaluates a documented grid of the unknowns and ranks it by that order (each
plant's first three targets met or not, then its distance to the isolation band, then the
ramps). FCPID never takes part in choosing: its figures are printed, for the chosen plant
only, as the prediction. The figures are printed as Markdown; ``--json`` writes them all.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import multiprocessing
import re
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
from host.identification.options import IdentifyOptions  # noqa: E402
from host.identification.stribeck import fit_direction  # noqa: E402
from host.identification.sweep import constant_speed_sweep  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.jsonio import json_safe  # noqa: E402
from host.metrics import ARCSEC, RESPONSE_BAND_RAD_S, SMOOTH_LIMIT_RAD  # noqa: E402
from host.params import REFERENCE_PARAMS, load_params  # noqa: E402
from host.tuning import DEFAULT_RULE  # noqa: E402
from protocol.image import FeatureFlag, FrictionParams  # noqa: E402
from protocol.tomlschema import ConfigError  # noqa: E402
from protocol.uds import SegmentSpec  # noqa: E402
from workbench.cosim_runner import CosimSequenceRunner  # noqa: E402
from workbench.cosim_tuning import ziegler_nichols  # noqa: E402
from workbench.platform_truth import friction_truth  # noqa: E402

PAPER_PID = {"lowest_smooth_speed_deg_s": 0.0328, "isolation_db": -38.1}
PAPER_FCPID = {"steady_state_error_deg_s": 0.05, "response_time_ms": 15.0,
               "lowest_smooth_speed_deg_s": 0.0043, "isolation_db": -44.7}
ORACLE_TARGET = {"steady_state_error_deg_s": 0.05, "response_time_ms": 20.0,
                 "overshoot_pct": 30.0}
"""Target 2: what perfect friction knowledge must reach on the paper's plant (its FCPID did)."""
CRAWL_TARGET = {"steady_state_error_deg_s": 0.1, "overshoot_pct": 20.0}
"""Target 3: the PID baseline's visible crawl and overshoot in Exp. 1 (at least these)."""
ISOLATION_BAND_DB = 2.0
SMOOTH_SPEEDS_DEG_S = (0.0328, 0.05, 0.1)
"""Target 5: the PID ramps that must be smooth."""
IDENTIFICATION_TOLERANCE = {"f_k": 0.05, "m_v": 0.05, "omega_s": 0.25}
PROFILE_SPEEDS_DEG_S = tuple(float(v) for v in np.geomspace(0.001, 0.3, 10))

SEARCH_GRID = {
    "axis.inertia_scale": (1.0, 0.7, 0.5),
    "gyro.bandwidth_hz": (100.0, 70.0),
    "gyro.delay_samples": (0, 4),
    "presliding.stiffness_nm_per_rad": (1.5e3, 1.5e4),
    "presliding.damping_nms_per_rad": (0.5, 3.0, 18.0),
    "presliding.elastic_fraction": (0.9, 0.5),
    "memory.slip_distance_rad": (0.0, 5e-4, 2e-3),
}
"""Unknown plant parameters searched. ``axis.inertia_scale`` scales both inertias of the
reference (payload 0.018, shaft 0.004 kg·m²): critical proportioning scales every gain with
the inertia, so a lighter axis has a softer loop against the same friction at the same
bandwidth. ``memory.slip_distance_rad`` sets both directions. The gyro's output lag and
delay set the loop's bandwidth; the bearing's pre-sliding stiffness and damping, and the
frictional memory, the friction's dynamics. Everything else stays at the defaults.
Structural modes were tried in earlier rounds (docs/calibration.md)."""
SCALED_INERTIA_KG_M2 = {"load_inertia_kg_m2": 0.018, "motor_inertia_kg_m2": 0.004}
"""What ``axis.inertia_scale`` multiplies: the axis the search started from (the reference
before this calibration), so the grid means the same whatever the defaults are now."""

REFINE_STEPS: dict[str, tuple[str, float, float, float]] = {
    "axis.inertia_scale": ("times", 0.85, 0.05, 4.0),
    "gyro.bandwidth_hz": ("times", 0.85, 20.0, 400.0),
    "gyro.delay_samples": ("plus", 1, 0, 8),
    "presliding.stiffness_nm_per_rad": ("times", 1.5, 300.0, 1e5),
    "presliding.damping_nms_per_rad": ("times", 2.0, 0.1, 50.0),
    "presliding.elastic_fraction": ("plus", 0.1, 0.0, 0.9),
    "memory.slip_distance_rad": ("times", 2.0, 1.25e-4, 8e-3),
}
"""``--refine``: the moves of the local search from the grid's best plant (kind, step, lowest,
highest): a factor or an increment each way, within physical bounds."""
REFINE_MIN_GAIN_DB = 0.1
"""A move is taken only if it brings the isolation at least this much closer (or meets a
higher-priority target it did not): below that, differences are the seeds' spread."""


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


def _runners(platform, params) -> dict:
    """The PID baseline image, its runner and the oracle's (the same image plus the rig's
    friction of the previous period)."""
    image = build_controller_image(params.with_features(FeatureFlag.pid_baseline()))
    return {"image": image, "pid": CosimSequenceRunner(image, platform, seed=platform.seed),
            "oracle": CosimSequenceRunner(image, platform, seed=platform.seed, oracle=True)}


def _tuning(platform, rule: str) -> tuple[dict, object]:
    tuning = ziegler_nichols(load_params(REFERENCE_PARAMS), platform, rule)
    return ({"rule": rule, "speed_ku": tuning.speed.gain, "speed_tu_s": tuning.speed.period_s,
             "position_ku": tuning.position.gain, "kp": tuning.params.kp,
             "ki": tuning.params.ki, "kd": tuning.params.kd, "kpos": tuning.params.kpos,
             "loop_bandwidth_hz": tuning.loop_bandwidth_hz}, tuning.params)


SQUARE_SEEDS = 5
"""Targets 2 and 3 are judged on Exp. 1 over this many noise seeds, each by its worst seed:
a plant at the edge of a target for one seed would miss it on the next."""


def worst_square(runs: list[dict], bound: bool) -> dict:
    """One Exp. 1 figure set from several seeds' (``as_json``): for a bound (the oracle) the
    worst of each figure (largest error, response and overshoot; a response that never
    settles in one seed is missing); for a crawl (the PID) the mildest (smallest error and
    overshoot), since the crawl must show in every seed."""
    pick = max if bound else min
    out = {"steady_state_error_deg_s": pick(r["steady_state_error_deg_s"] for r in runs),
           "overshoot_pct": pick((r["overshoot_pct"] or 0.0) for r in runs),
           "seeds": len(runs)}
    responses = [r["response_time_ms"] for r in runs]
    out["response_time_ms"] = (None if any(v is None for v in responses)
                               else pick(responses)) if bound else None
    if out["response_time_ms"] is None:
        out["response_time_reason"] = ("never settles in at least one seed" if bound
                                       else "not judged for the PID")
    return out


def screen(platform, rule: str = DEFAULT_RULE) -> dict:
    """Targets 2-4 (cheap): tuning, the PID's and the oracle's square wave over SQUARE_SEEDS
    seeds, PID isolation."""
    tuning, params = _tuning(platform, rule)
    runners = _runners(platform, params)
    scal = runners["image"].header.scalings
    squares: dict[str, list[dict]] = {"pid": [], "oracle": []}
    for _ in range(SQUARE_SEEDS):  # each run draws the runner's next seed
        for name in squares:
            metrics, _ = square_wave(runners[name], scal)
            squares[name].append(metrics.as_json())
    iso = isolation(runners["pid"], scal, platform.base.frequency_hz)
    return {"tuning": tuning,
            "pid": {"square": worst_square(squares["pid"], bound=False),
                    "square_seeds": squares["pid"], "isolation_db": iso.isolation_db,
                    "isolation_max_error_deg": math.degrees(iso.max_error_rad)},
            "oracle": {"square": worst_square(squares["oracle"], bound=True),
                       "square_seeds": squares["oracle"]}}


def complete(platform, result: dict, rule: str = DEFAULT_RULE) -> dict:
    """Targets 1 and 5 for a screened plant: the identification sweep and the PID ramps."""
    _, params = _tuning(platform, rule)
    runners = _runners(platform, params)
    scal = runners["image"].header.scalings
    pid = result["pid"]
    pid["identification_sweep"] = sweep_steadiness(runners["pid"], scal, platform)
    pid["ramp_max_error_arcsec"] = {
        f"{v:g}": ramp(runners["pid"], scal, math.radians(v)).max_error_rad / ARCSEC
        for v in SMOOTH_SPEEDS_DEG_S}
    return result


def targets(result: dict) -> dict:
    """Each of the five targets: met or not, with the figure it was judged on."""
    pid, oracle = result["pid"], result["oracle"]
    out: dict = {}
    sweep = pid.get("identification_sweep")
    if sweep is not None:
        errors = sweep["errors_pct"]
        worst = {k: max((abs(errors[d][k]) if errors[d][k] is not None else math.inf)
                        for d in ("cw", "ccw")) for k in IDENTIFICATION_TOLERANCE}
        out["identification"] = {"met": all(worst[k] <= 100 * tol for k, tol in
                                            IDENTIFICATION_TOLERANCE.items()),
                                 "worst_error_pct": worst}
    sq = oracle["square"]
    response = sq["response_time_ms"]
    out["oracle"] = {"met": sq["steady_state_error_deg_s"] <= ORACLE_TARGET[
        "steady_state_error_deg_s"] and response is not None and response <= ORACLE_TARGET[
        "response_time_ms"] and (sq["overshoot_pct"] or 0.0) <= ORACLE_TARGET["overshoot_pct"],
                     **{k: sq[k] for k in ORACLE_TARGET}}
    psq = pid["square"]
    out["pid_crawl"] = {"met": psq["steady_state_error_deg_s"] >= CRAWL_TARGET[
        "steady_state_error_deg_s"] and (psq["overshoot_pct"] or 0.0) >= CRAWL_TARGET[
        "overshoot_pct"], **{k: psq[k] for k in CRAWL_TARGET}}
    excess = max(0.0, abs(pid["isolation_db"] - PAPER_PID["isolation_db"]) - ISOLATION_BAND_DB)
    out["pid_isolation"] = {"met": excess == 0.0, "isolation_db": pid["isolation_db"],
                            "beyond_band_db": excess}
    ramps = pid.get("ramp_max_error_arcsec")
    if ramps is not None:
        out["pid_ramps"] = {"met": all(e <= SMOOTH_LIMIT_RAD / ARCSEC for e in ramps.values()),
                            "max_error_arcsec": ramps}
    return out


def rank_key(result: dict) -> tuple:
    """The owner's order of priority: identification, oracle, PID crawl (met first), then the
    distance beyond the isolation band, then the ramps. A target not evaluated counts as
    not met."""
    t = result["targets"]

    def unmet(name: str) -> bool:
        return not t.get(name, {}).get("met", False)

    return (unmet("identification"), unmet("oracle"), unmet("pid_crawl"),
            round(t["pid_isolation"]["beyond_band_db"], 3), unmet("pid_ramps"))


def evaluate(platform, rule: str = DEFAULT_RULE, profile: bool = True) -> dict:
    """Every target for one platform, then (the prediction, never used to choose) the paper's
    FCPID; with ``profile`` the lowest smooth speed of PID, oracle and FCPID, the ramp profile
    and the constant-speed holds."""
    out = complete(platform, screen(platform, rule), rule)
    tuning = out["tuning"]
    _, params = _tuning(platform, rule)
    out["sliding_stability"] = sliding_stability(platform, tuning["kp"])
    out["targets"] = targets(out)
    runners = _runners(platform, params)
    fcpid_image = build_controller_image(params.with_features(FeatureFlag.fcpid()))
    runners["fcpid"] = CosimSequenceRunner(fcpid_image, platform, seed=platform.seed)
    scal = fcpid_image.header.scalings
    sq, _ = square_wave(runners["fcpid"], scal)
    iso = isolation(runners["fcpid"], scal, platform.base.frequency_hz)
    out["fcpid"] = {"square": sq.as_json(), "isolation_db": iso.isolation_db,
                    "isolation_max_error_deg": math.degrees(iso.max_error_rad)}
    if profile:
        for name in ("pid", "oracle", "fcpid"):
            search = lowest_smooth_speed(runners[name], scal)
            out[name]["lowest_smooth_speed_deg_s"] = search.lowest_deg_s
            if search.reason:
                out[name]["lowest_smooth_speed_reason"] = search.reason
        errors = {v: ramp(runners["pid"], scal, math.radians(v)).max_error_rad
                  for v in PROFILE_SPEEDS_DEG_S}
        out["pid"]["ramp_profile_arcsec"] = {f"{v:.4g}": e / ARCSEC for v, e in errors.items()}
        out["pid"]["constant_speed"] = constant_speed_holds(runners["pid"], scal)
    return out


def sweep_steadiness(runner: CosimSequenceRunner, scalings, platform) -> dict:
    """Can ``fcpid identify`` measure the friction on this plant? Its own constant-speed
    sweep (re-runs included), on the factory PID in the co-simulation: the Stribeck-region
    speeds where the loop slid steadily, per direction, and what the identification's own
    fits make of the sweep (with the true f_max standing in for the breakaway test): f_k,
    m_v and omega_s errors against the truth in %, omega_s None when no steady point shows
    the curve's rise."""
    options = IdentifyOptions()
    sweep = constant_speed_sweep(runner.run, scalings, options)
    points = sweep["points"]
    region = set(options.stribeck_speeds_rad_s)
    steady = {d: [p["reference_rad_s"] for p in pts if p["reference_rad_s"] in region
                  and p["steady"]] for d, pts in points.items()}
    truth = friction_truth(platform)
    errors: dict = {}
    for direction, pts in points.items():
        try:
            friction, _ = fit_direction(pts, {"f_max": truth[direction]["f_max"]}, options)
        except RuntimeError:  # fewer than three steady points for the line
            errors[direction] = dict.fromkeys(IDENTIFICATION_TOLERANCE)
            continue
        errors[direction] = {k: None if friction[k] is None else
                             (friction[k] / truth[direction][k] - 1) * 100.0
                             for k in IDENTIFICATION_TOLERANCE}
    return {"stribeck_speeds_rad_s": sorted(region), "steady_rad_s": steady,
            "steady_points": sum(len(v) for v in steady.values()),
            "of": 2 * len(region), "reruns": sweep["rerun_points"],
            "relaxation_rad": sweep["relaxation_rad"], "errors_pct": errors,
            "omega_s_error_pct": {d: errors[d]["omega_s"] for d in errors}}


def _nest(flat: dict[str, float]) -> dict:
    doc: dict = {}
    for key, value in flat.items():
        if key == "memory.slip_distance_rad":
            doc.setdefault("memory", {}).update(slip_distance_cw_rad=value,
                                                slip_distance_ccw_rad=value)
            continue
        if key == "axis.inertia_scale":
            doc.setdefault("axis", {}).update({k: v * value for k, v in
                                               SCALED_INERTIA_KG_M2.items()})
            continue
        section, name = key.rsplit(".", 1)
        doc.setdefault(section, {})[name] = value
    return doc


def grid_platform(flat: dict[str, float]):
    """The platform of one grid point, with as many sub-steps as its stiffest dynamics need
    (the config refuses too few and names the count)."""
    doc = _nest(flat)
    while True:
        try:
            return platform_from_mapping(doc)
        except ConfigError as exc:
            needed = [int(n) for n in re.findall(r"needs axis\.sub_steps >= (\d+)", str(exc))]
            if not needed or doc.get("axis", {}).get("sub_steps", 0) >= max(needed):
                raise
            doc.setdefault("axis", {})["sub_steps"] = max(needed)


def _grid() -> list[dict[str, float]]:
    names = list(SEARCH_GRID)
    return [dict(zip(names, values, strict=True))
            for values in itertools.product(*SEARCH_GRID.values())]


def _screen_one(args: tuple[dict[str, float], str]) -> dict:
    flat, rule = args
    try:
        platform = grid_platform(flat)
        result = screen(platform, rule)
    except (ConfigError, RuntimeError, ValueError) as exc:  # ScalingError: gains out of range
        return {"overrides": flat, "skipped": str(exc)}
    result["overrides"] = flat
    result["targets"] = targets(result)
    return result


def _complete_one(args: tuple[dict, str]) -> dict:
    result, rule = args
    platform = grid_platform(result["overrides"])
    result = complete(platform, result, rule)
    result["targets"] = targets(result)
    return result


def search(rule: str, workers: int = 2) -> list[dict]:
    """Rank every grid plant (see :func:`rank_key`). Stage one screens every plant on
    targets 2-4; stage two measures targets 1 and 5 on the plants that met 2 and 3 (if one of
    them meets target 1 it outranks every plant that did not meet 2 and 3), or on every plant
    when none of them does. Returns the ranked plants, skipped ones last with the reason."""
    grid = _grid()
    with multiprocessing.Pool(workers) as pool:
        screened = []
        for i, row in enumerate(pool.imap(_screen_one, [(flat, rule) for flat in grid]), 1):
            screened.append(row)
            _progress(f"screen {i}/{len(grid)}", row)
        rows = [r for r in screened if "skipped" not in r]
        first = [r for r in rows if r["targets"]["oracle"]["met"]
                 and r["targets"]["pid_crawl"]["met"]]
        rest = [r for r in rows if r not in first]
        batches = [first, rest] if first else [rows]
        completed: list[dict] = []
        for batch in batches:
            for i, row in enumerate(pool.imap(_complete_one, [(r, rule) for r in batch]), 1):
                completed.append(row)
                _progress(f"complete {i}/{len(batch)}", row)
            if any(r["targets"]["identification"]["met"] for r in completed):
                break
    keys = {json.dumps(r["overrides"], sort_keys=True) for r in completed}
    ranked = completed + [r for r in rows if json.dumps(r["overrides"], sort_keys=True)
                          not in keys]
    ranked.sort(key=rank_key)
    return ranked + [r for r in screened if "skipped" in r]


def _moves(flat: dict[str, float]) -> list[dict[str, float]]:
    """The plants one REFINE_STEPS move away from ``flat``."""
    out = []
    for key, (kind, step, lo, hi) in REFINE_STEPS.items():
        value = flat.get(key, _default(key))
        for new in ((value * step, value / step) if kind == "times"
                    else (value + step, value - step)):
            new = round(new, 10) if kind == "plus" else new
            if lo <= new <= hi and not math.isclose(new, value):
                out.append({**flat, key: int(new) if isinstance(step, int) else new})
    return out


def _default(key: str) -> float:
    """A search key's value on the default platform."""
    platform = platform_from_mapping({})
    if key == "axis.inertia_scale":
        return platform.axis.load_inertia_kg_m2 / SCALED_INERTIA_KG_M2["load_inertia_kg_m2"]
    if key == "memory.slip_distance_rad":
        return platform.memory.slip_distance_cw_rad
    section, name = key.split(".")
    return getattr(getattr(platform, section), name)


def _better(new: dict, old: dict) -> bool:
    """Does ``new`` outrank ``old`` by more than the noise (REFINE_MIN_GAIN_DB)?"""
    a, b = rank_key(new), rank_key(old)
    if a[:3] != b[:3]:
        return a[:3] < b[:3]
    return a[3] < b[3] - REFINE_MIN_GAIN_DB


def refine(start: dict, rule: str, workers: int = 2, max_steps: int = 20) -> list[dict]:
    """Steepest-descent local search from a grid plant: every REFINE_STEPS move is evaluated
    (targets 1-5), the best move that outranks the current plant is taken, until none does.
    Returns the path, the final plant last."""
    path = [start]
    with multiprocessing.Pool(workers) as pool:
        for _ in range(max_steps):
            current = path[-1]
            candidates = [r for r in pool.map(_evaluate_one, [(m, rule) for m in
                                                           _moves(current["overrides"])])
                          if "skipped" not in r]
            for row in candidates:
                _progress("refine", row)
            better = [r for r in candidates if _better(r, current)]
            if not better:
                break
            path.append(min(better, key=rank_key))
            _progress("refine: taken", path[-1])
    return path


def _evaluate_one(args: tuple[dict[str, float], str]) -> dict:
    flat, rule = args
    row = _screen_one((flat, rule))
    return row if "skipped" in row else _complete_one((row, rule))


def _progress(stage: str, row: dict) -> None:
    if "skipped" in row:
        print(f"{stage}: skip {row['overrides']}: {row['skipped']}", file=sys.stderr)
        return
    t = row["targets"]
    marks = "".join("+" if t.get(k, {}).get("met") else ("-" if k in t else "?")
                    for k in ("identification", "oracle", "pid_crawl", "pid_isolation",
                              "pid_ramps"))
    print(f"{stage}: {marks} iso {row['pid']['isolation_db']:.1f} dB  {row['overrides']}",
          file=sys.stderr)


def _speed(entry: dict) -> str:
    lss = entry.get("lowest_smooth_speed_deg_s", math.nan)
    if lss is not None and math.isnan(lss):
        return "—"
    if lss is None:
        return f"> {RAMP_SEARCH_DEG_S[1]:g} °/s"
    return f"≤ {lss:g} °/s" if lss <= RAMP_SEARCH_DEG_S[0] else f"{lss:.3g} °/s"


def _square(entry: dict) -> str:
    sq = entry["square"]
    response = ("never" if sq["response_time_ms"] is None
                else f"{sq['response_time_ms']:.0f} ms")
    return (f"{sq['steady_state_error_deg_s']:.3g} °/s, {response}, "
            f"{sq['overshoot_pct'] or 0:.0f} %")


def _errors(sweep: dict) -> str:
    errors = sweep["errors_pct"]

    def cell(value: float | None) -> str:
        return "—" if value is None else f"{value:+.0f} %"

    return " / ".join(cell(errors[d]["omega_s"]) for d in ("cw", "ccw"))


def _marks(t: dict) -> str:
    return " ".join(f"{k}: {'met' if t[k]['met'] else 'no'}" for k in (
        "identification", "oracle", "pid_crawl", "pid_isolation", "pid_ramps") if k in t)


def _plant(overrides: dict) -> str:
    return ", ".join(f"{k} {v:g}" for k, v in overrides.items())


def summary(document: dict) -> str:
    """The figures beside the paper's, as Markdown (the JSON holds everything)."""
    if "ranked" in document:
        lines = ["| rank | plant | 1 ω_s cw / ccw | 2 oracle Exp. 1 | 3 PID Exp. 1 | "
                 "4 PID isolation | 5 PID ramps |", "|---|---|---|---|---|---|---|"]
        for i, row in enumerate(r for r in document["ranked"] if "skipped" not in r):
            if i >= document.get("rows", 15):
                break
            t, pid = row["targets"], row["pid"]
            sweep = pid.get("identification_sweep")
            ramps = t.get("pid_ramps")
            lines.append(
                f"| {i + 1} | {_plant(row['overrides'])} | "
                f"{_errors(sweep) if sweep else '—'} | {_square(row['oracle'])} | "
                f"{_square(pid)} | {pid['isolation_db']:.1f} dB | "
                + ("—" if ramps is None else ("smooth" if ramps["met"] else "rough")) + " |")
        return "\n".join(lines)
    t, pid, oracle, fcpid = (document[k] for k in ("tuning", "pid", "oracle", "fcpid"))
    sweep = pid["identification_sweep"]
    ramps = pid["ramp_max_error_arcsec"]
    return "\n".join([
        f"{document['platform']}: K_u {t['speed_ku']:.3g} N·m/(rad/s), T_u "
        f"{t['speed_tu_s'] * 1e3:.3g} ms; Kp {t['kp']:.3g}, Ki {t['ki']:.4g}, Kd {t['kd']:.3g}, "
        f"kpos {t['kpos']:.3g} /s; {sweep['steady_points']} of {sweep['of']} Stribeck-region "
        f"sweep points steady ({sweep['reruns']} re-run); omega_s from the sweep "
        f"{_errors(sweep)}",
        "",
        "| target | figure | met |",
        "|---|---|---|",
        f"| 1 identification (f_k, m_v 5 %, ω_s 25 %) | ω_s {_errors(sweep)} | "
        f"{document['targets']['identification']['met']} |",
        f"| 2 oracle Exp. 1 (≤ 0.05 °/s, ≤ 20 ms, ≤ 30 %) | {_square(oracle)} | "
        f"{document['targets']['oracle']['met']} |",
        f"| 3 PID Exp. 1 crawl (≥ 0.1 °/s, ≥ 20 %) | {_square(pid)} | "
        f"{document['targets']['pid_crawl']['met']} |",
        f"| 4 PID isolation (−38.1 ± 2 dB) | {pid['isolation_db']:.1f} dB | "
        f"{document['targets']['pid_isolation']['met']} |",
        "| 5 PID ramps smooth at 0.0328, 0.05, 0.1 °/s | "
        + ", ".join(f"{e:.2g}″" for e in ramps.values())
        + f" | {document['targets']['pid_ramps']['met']} |",
        "",
        "| figure | PID | oracle | FCPID (prediction) | paper PID | paper FCPID |",
        "|---|---|---|---|---|---|",
        f"| Exp. 1 error, response, overshoot | {_square(pid)} | {_square(oracle)} | "
        f"{_square(fcpid)} | crawl, large | ≤ {PAPER_FCPID['steady_state_error_deg_s']} °/s, "
        f"< {PAPER_FCPID['response_time_ms']:g} ms, no big overshoot |",
        f"| Exp. 2 lowest smooth speed | {_speed(pid)} | {_speed(oracle)} | {_speed(fcpid)} | "
        f"{PAPER_PID['lowest_smooth_speed_deg_s']} °/s | "
        f"{PAPER_FCPID['lowest_smooth_speed_deg_s']} °/s |",
        f"| Exp. 3 isolation | {pid['isolation_db']:.1f} dB | — | "
        f"{fcpid['isolation_db']:.1f} dB | {PAPER_PID['isolation_db']} dB | "
        f"{PAPER_FCPID['isolation_db']} dB |",
        *([_constant(pid)] if "constant_speed" in pid else []),
        "",
        _stability(document["sliding_stability"]),
    ])


def _constant(pid: dict) -> str:
    """The constant-speed holds as a table row: oscillating runs cw/ccw at each speed."""
    holds = pid["constant_speed"]
    runs = holds["cw"][f"{SQUARE_AMPLITUDE_DEG_S:g}"]["runs"]
    cell = " · ".join(f"{v}: {holds['cw'][v]['oscillating_runs']}/"
                      f"{holds['ccw'][v]['oscillating_runs']}" for v in holds["cw"])
    return f"| PID held at °/s: runs of {runs} oscillating cw/ccw | {cell} | | | | |"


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
    return (f"memory-less steady sliding under Kp {kp:.3g} N·m·s/rad — " + "; ".join(parts)
            + " (frictional memory stabilises sliding inside such a band)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", help="platform TOML (default: the reference platform)")
    parser.add_argument("--rule", default=DEFAULT_RULE, help="ZN rule (see host/tuning.py RULES)")
    parser.add_argument("--search", action="store_true", help="rank the SEARCH_GRID plants")
    parser.add_argument("--refine", action="store_true",
                        help="with --search: then a local search (REFINE_STEPS) from the best")
    parser.add_argument("--workers", type=int, default=2, help="processes for --search")
    parser.add_argument("--json", type=Path, help="also write every figure as JSON")
    args = parser.parse_args()
    try:
        if args.search:
            document: dict = {"grid": {k: list(v) for k, v in SEARCH_GRID.items()},
                              "ranked": search(args.rule, max(1, args.workers))}
            if args.refine:
                path = refine(document["ranked"][0], args.rule, max(1, args.workers))
                document["refined"] = path
                document["ranked"] = [path[-1], *document["ranked"]]
        else:
            platform = load_platform(args.platform)
            document = {"platform": args.platform or "reference",
                        "axis": asdict(platform.axis), "presliding": asdict(platform.presliding),
                        "memory": asdict(platform.memory), "gyro": asdict(platform.gyro),
                        **evaluate(platform, args.rule),
                        "paper": {"pid": PAPER_PID, "fcpid": PAPER_FCPID}}
    except (ConfigError, OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        args.json.write_text(json.dumps(json_safe(document), indent=2, allow_nan=False) + "\n")
    print(summary(document))
    return 0


if __name__ == "__main__":
    sys.exit(main())
