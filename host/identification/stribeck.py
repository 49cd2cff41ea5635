"""The friction curve's fits (test 4): eq 9's line and the Stribeck speed, per direction.

**Stribeck speed** by two methods: the intersection of eq 10's line f_ms + m_v·w with the
measured curve (log-linear interpolation), and a direct least-squares fit of eq 7 (grid on
omega_s, linear in the rest). The one whose eq 7 curve, with the identified f_max, f_k and
m_v, fits the Stribeck-region points with the smaller RMS residual is used. Neither is
tried, and omega_s is reported as not identified (the report's ``error``), unless a
steady point stands a tenth of f_max - f_k above the eq 9 line: a sweep that only slid
steadily on the flat tail says nothing about where the curve rises.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from host.client import DriveError
from host.design import eq10_intercept, stribeck_magnitude
from host.identification.options import IdentifyOptions
from protocol.image import FrictionParams


def fit_line(points: list[dict[str, float]], from_speed: float) -> dict[str, float]:
    """Eq 9: least squares F = f_k + m_v·w over the high-speed points, with 95 % intervals."""
    w = np.array([p["speed_rad_s"] for p in points if p["reference_rad_s"] >= from_speed])
    f = np.array([p["friction_nm"] for p in points if p["reference_rad_s"] >= from_speed])
    if len(w) < 3:
        raise DriveError("fewer than three sweep points above the linear-fit speed")
    a = np.column_stack([np.ones_like(w), w])
    coef, *_ = np.linalg.lstsq(a, f, rcond=None)
    residuals = f - a @ coef
    dof = max(len(w) - 2, 1)
    sigma2 = float(np.sum(residuals ** 2) / dof)
    cov = sigma2 * np.linalg.inv(a.T @ a)
    half = 1.96 * np.sqrt(np.diag(cov))
    return {"f_k": float(coef[0]), "m_v": float(coef[1]), "f_k_ci95": float(half[0]),
            "m_v_ci95": float(half[1]), "residual_rms_nm": float(np.sqrt(np.mean(residuals ** 2))),
            "points": len(w)}


def stribeck_by_intersection(points: list[dict[str, float]], f_max: float, f_k: float,
                             m_v: float) -> float | None:
    """Eq 10: where F(w) - m_v·w falls through f_ms (log-linear interpolation)."""
    f_ms = eq10_intercept(f_max, f_k)
    pts = sorted((p["speed_rad_s"], p["friction_nm"] - m_v * p["speed_rad_s"]) for p in points
                 if p["speed_rad_s"] > 0)
    for (w0, g0), (w1, g1) in itertools.pairwise(pts):
        if g0 >= f_ms > g1:
            x = (g0 - f_ms) / (g0 - g1)
            return float(math.exp(math.log(w0) + x * (math.log(w1) - math.log(w0))))
    return None


def stribeck_by_fit(points: list[dict[str, float]]) -> dict[str, float]:
    """Direct least squares of eq 7: grid on omega_s, linear in (f_k, f_max - f_k, m_v)."""
    w = np.array([p["speed_rad_s"] for p in points if p["speed_rad_s"] > 0])
    f = np.array([p["friction_nm"] for p in points if p["speed_rad_s"] > 0])
    best = None
    for ws in np.geomspace(1e-4, 0.1, 400):
        a = np.column_stack([np.ones_like(w), np.exp(-(w / ws) ** 2), w])
        coef, *_ = np.linalg.lstsq(a, f, rcond=None)
        rms = float(np.sqrt(np.mean((f - a @ coef) ** 2)))
        if best is None or rms < best[0]:
            best = (rms, ws, coef)
    rms, ws, coef = best
    return {"omega_s": float(ws), "f_k": float(coef[0]), "f_max": float(coef[0] + coef[1]),
            "m_v": float(coef[2]), "residual_rms_nm": rms}


def stribeck_rms(points: list[dict[str, float]], f_max: float, f_k: float, m_v: float,
                 omega_s: float, below: float) -> float:
    """RMS of eq 7 (given parameters) over the points below ``below`` rad/s."""
    sel = [p for p in points if 0 < p["speed_rad_s"] < below]
    if not sel:
        return math.inf
    model = FrictionParams(f_max=f_max, f_k=f_k, omega_s=omega_s, m_v=m_v)
    err = [p["friction_nm"] - stribeck_magnitude(model, p["speed_rad_s"]) for p in sel]
    return float(np.sqrt(np.mean(np.square(err))))


def fit_direction(points: list[dict[str, Any]], breakaway: dict[str, Any],
                  o: IdentifyOptions) -> tuple[dict[str, float | None], dict[str, Any]]:
    """One direction's friction from its breakaway and sweep points: (the four parameters,
    the details). f_k and m_v come from the eq 9 line, omega_s from the better of eq 10 and an
    eq 7 fit; omega_s is None, with the reason in the details, when fewer than
    ``o.min_rise_points`` steady points show the curve's rise above that line."""
    pts = [p for p in points if p["steady"]]
    line = fit_line(pts, o.linear_from_rad_s)
    f_max = breakaway["f_max"]
    details: dict[str, Any] = {
        "breakaway": {k: v for k, v in breakaway.items() if k != "traces"},
        "line_eq9": line,
        "unsteady_points": [p["reference_rad_s"] for p in points if not p["steady"]],
    }
    friction: dict[str, float | None] = {"f_max": f_max, "f_k": line["f_k"], "omega_s": None,
                                         "m_v": line["m_v"]}
    rise = o.rise_fraction * (f_max - line["f_k"])
    risen = [p for p in pts
             if p["friction_nm"] - line["f_k"] - line["m_v"] * p["speed_rad_s"] >= rise]
    if len(risen) < o.min_rise_points:
        details["omega_s_method"] = None
        details["omega_s_reason"] = (
            f"not identified: {len(risen)} steady sweep point(s) above the eq 9 line by "
            f"{o.rise_fraction:.0%} of f_max - f_k, {o.min_rise_points} needed, so the "
            f"Stribeck rise was not seen; {_unsteady_summary(points)}")
        return friction, details
    inter = stribeck_by_intersection(pts, f_max, line["f_k"], line["m_v"])
    fit = stribeck_by_fit(pts)
    candidates = {"eq10_intersection": inter, "eq7_least_squares": fit["omega_s"]}
    scores = {name: stribeck_rms(pts, f_max, line["f_k"], line["m_v"], ws,
                                 o.linear_from_rad_s) if ws else math.inf
              for name, ws in candidates.items()}
    chosen = min(scores, key=scores.get)
    friction["omega_s"] = candidates[chosen]
    details.update({
        "omega_s_eq10": inter, "omega_s_eq7_fit": fit, "omega_s_rms_nm": scores,
        "omega_s_method": chosen,
        "omega_s_reason": (f"{chosen}: smaller RMS of eq 7 over the Stribeck-region points "
                           f"({scores[chosen] * 1e3:.3f} mN·m)"),
    })
    return friction, details


def _unsteady_summary(points: list[dict[str, Any]]) -> str:
    """Why the sweep points that were left out of the fits were, in a sentence."""
    unsteady = [p for p in points if not p["steady"]]
    if not unsteady:
        return "every point slid steadily: omega_s may lie below the slowest sweep speed"
    speeds = ", ".join(f"{p['reference_rad_s']:.2g}" for p in unsteady)
    reasons = [f"{p['reference_rad_s']:.2g} rad/s: {p['reason']}" for p in unsteady
               if p.get("reason")]
    text = f"not sliding steadily at {speeds} rad/s"
    if not reasons:
        return text + " (the speed loop stick-slips or rings there)"
    text += f" ({'; '.join(reasons)})"
    if any("stick-slip" in r for r in reasons):
        text += ("; the speed loop stick-slips on this curve: a stiffer loop, or a given "
                 "omega_s")
    return text


def fit_both_directions(points: dict[str, list[dict[str, Any]]],
                        breakaways: dict[str, dict[str, Any]], o: IdentifyOptions
                        ) -> dict[str, Any]:
    """Both directions' friction (:func:`fit_direction`) as report entries: ``cw``, ``ccw``,
    ``details``; ``o.fallback_omega_s_rad_s`` fills an unidentified omega_s (``warnings``
    says so); ``error`` names any omega_s still missing."""
    report: dict[str, Any] = {"details": {}}
    warnings = []
    for direction, fallback in zip(("cw", "ccw"), o.fallback_omega_s_rad_s or (None, None),
                                   strict=True):
        friction, details = fit_direction(points[direction], breakaways[direction], o)
        if friction["omega_s"] is None and fallback is not None:
            friction["omega_s"] = fallback
            details["omega_s_method"] = "given"
            details["omega_s_reason"] = (f"given as {fallback:.6g} rad/s; the sweep's was "
                                         + details["omega_s_reason"])
            warnings.append(f"{direction}: omega_s {fallback:.6g} rad/s is given, not "
                            "identified (the sweep did not see the Stribeck rise)")
        report[direction], report["details"][direction] = friction, details
    unidentified = [d for d in ("cw", "ccw") if report[d]["omega_s"] is None]
    if unidentified:
        report["error"] = (f"omega_s not identified ({', '.join(unidentified)}): "
                           + "; ".join(f"{d}: {report['details'][d]['omega_s_reason']}"
                                       for d in unidentified))
    if warnings:
        report["warnings"] = warnings
    return report


