"""The pre-sliding test's fits (test 2): the stiffness, the Dahl exponent, and macroscopic
motion for the transition time (test 5).

**Pre-sliding** (per direction): a slow torque ramp from zero to 80 % of f_max and back.
The stiffness is the slope of torque against the encoder angle on the loading branch
(and, separately, the unloading one). An encoder count quantises the angle, so the fit
uses the instants the count changes, where the angle is known exactly (a multiple of the
count), not every sample: two counts of travel already give the slope. ``range_rad`` is
f_max/stiffness, the deflection of that spring at breakaway; the breakaway displacement
beside it includes the creep of the last few per cent before sliding.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from host.identification.options import MACRO_CONFIRM_GROWTH, MACRO_CONFIRM_TICKS


def macroscopic_motion_tick(travel_rad: np.ndarray, start: int, range_rad: float,
                            count_rad: float) -> int | None:
    """First tick from ``start`` at which the shaft has travelled beyond ``range_rad`` (the
    pre-sliding range; ``travel_rad`` counts in the direction of motion) and goes on: it stays
    beyond for MACRO_CONFIRM_TICKS and travels MACRO_CONFIRM_GROWTH of the range further (at
    least two encoder counts) meanwhile. None if it never does."""
    growth = max(MACRO_CONFIRM_GROWTH * range_rad, 2.0 * count_rad)
    beyond = travel_rad > range_rad
    for k in np.flatnonzero(beyond[start:]) + start:
        end = k + MACRO_CONFIRM_TICKS
        if end >= len(travel_rad):
            return None
        if beyond[k:end + 1].all() and travel_rad[end] - travel_rad[k] >= growth:
            return int(k)
    return None


def presliding_stiffness(torque_nm: np.ndarray, travel_rad: np.ndarray, count_rad: float
                         ) -> dict[str, Any]:
    """Stiffness (N·m/rad) of one monotonic branch of a slow torque ramp.

    A quantised encoder knows the angle exactly only where its count changes: there the angle
    crossed a count boundary. Each change to a count not seen before on this branch gives one
    (torque, count) point, the torque taken halfway between the two ticks; a least-squares line
    through those between 5 % and 95 % of the branch's torque span gives the slope. Where in
    its count the shaft started, and which boundary a change marks in each direction, is an
    offset common to every point of the branch: it drops out of the slope.
    ``stiffness_nm_per_rad`` is None with fewer than two such points."""
    direction = 1 if torque_nm[-1] > torque_nm[0] else -1  # loading or unloading
    counts = np.rint(travel_rad / count_rad).astype(np.int64)
    extreme = np.maximum.accumulate(counts * direction)
    changes = np.flatnonzero(extreme[1:] > extreme[:-1]) + 1  # a count not seen before
    t = 0.5 * (torque_nm[changes - 1] + torque_nm[changes])
    x = counts[changes] * count_rad
    lo, hi = sorted((float(torque_nm[0]), float(torque_nm[-1])))
    span = hi - lo
    used = (t >= lo + 0.05 * span) & (t <= lo + 0.95 * span)
    t, x = t[used], x[used]
    out: dict[str, Any] = {"points": len(t), "stiffness_nm_per_rad": None,
                           "torque_nm": t.tolist(), "deflection_rad": x.tolist()}
    if len(t) >= 2:
        line = np.polyfit(t, x, 1)  # rad per N·m, rad
        if line[0] > 0:
            out["stiffness_nm_per_rad"] = 1.0 / float(line[0])
            if len(t) > 2:  # two points always lie on their line: no residual to report
                out["residual_rms_rad"] = float(np.std(x - np.polyval(line, t)))
    return out


DAHL_EXPONENTS = np.round(np.arange(0.1, 4.0001, 0.05), 2)
"""Exponents tried by :func:`dahl_fit` (the image's range, 0.05 apart)."""


def dahl_deflection(torque_nm: np.ndarray, f_c: float, exponent: float) -> np.ndarray:
    """Deflection per unit compliance of Dahl's law from rest, dF/dx = k·(1 - F/F_c)^i, at the
    torques given (below F_c): x·k = F_c/(1-i)·(1 - (1 - F/F_c)^(1-i)), or -F_c·ln(1 - F/F_c)
    for i = 1 (rad·N·m/rad)."""
    u = np.clip(torque_nm / f_c, 0.0, 1.0 - 1e-9)
    if abs(exponent - 1.0) < 1e-9:
        return -f_c * np.log1p(-u)
    return f_c / (1.0 - exponent) * (1.0 - (1.0 - u) ** (1.0 - exponent))


def dahl_fit(torque_nm: list[float], deflection_rad: list[float], f_c: float
             ) -> dict[str, float] | None:
    """Dahl's law fitted to a loading branch from rest (the count-change points of
    :func:`presliding_stiffness`): for each exponent of DAHL_EXPONENTS, least squares of the
    deflection as an offset plus the compliance 1/k times :func:`dahl_deflection` (both linear),
    and the exponent with the smallest residual. None with fewer than three points."""
    t, x = np.asarray(torque_nm), np.asarray(deflection_rad)
    if len(t) < 3 or f_c <= 0:
        return None
    best = None
    for exponent in DAHL_EXPONENTS:
        a = np.column_stack([np.ones_like(t), dahl_deflection(t, f_c, float(exponent))])
        coef, *_ = np.linalg.lstsq(a, x, rcond=None)
        if coef[1] <= 0:
            continue
        rms = float(np.sqrt(np.mean((x - a @ coef) ** 2)))
        if best is None or rms < best[0]:
            best = (rms, float(exponent), 1.0 / float(coef[1]))
    if best is None:
        return None
    return {"exponent": best[1], "stiffness_nm_per_rad": best[2], "residual_rms_rad": best[0]}


