"""Frictional memory in the sweep (test 3): how far a point's torque was still relaxing,
and the relaxation length L fitted per point as a first-order memory over travel; a
direction's L is the median of its accepted fits (:mod:`host.identification.sweep` plans
and judges the points with it)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

SETTLE_BLOCKS = 8
"""A point's window is cut into this many blocks to estimate the noise of its torque mean."""
RELAXATION_SKIP_S = 0.05
"""The relaxation fit skips each segment's first 50 ms: the speed loop's own step response
(a few milliseconds at the reference's 76 Hz loop), not the friction's memory."""
RELAXATION_MIN_S = 0.1
"""...and accepts only relaxations slower than this at the point's speed (length/speed, s):
twice the skipped start, so what it fitted is not the tail of the loop's transient."""
RELAXATION_SAMPLES = 400
"""The fit runs on block means of the torque, at most this many per segment."""
RELAXATION_FIT_FROM = 0.5
"""...from this many fitted lengths into the segment (refitted until that holds): the
first, most non-linear part of a large step is left out."""
RELAXATION_GRID = np.geomspace(0.01, 3.0, 120)
"""Relaxation lengths tried, as fractions of the fitted travel."""


def torque_settling(torque_nm: np.ndarray) -> tuple[float, float]:
    """A window's torque drift and its noise: (the mean of the window's second half minus
    that of its first, the standard error of that difference), both N·m. The error comes
    from the scatter of SETTLE_BLOCKS block means about their straight line, so that a trend
    does not pass for noise; (0, inf) for a window too short to tell."""
    n = len(torque_nm) // SETTLE_BLOCKS * SETTLE_BLOCKS
    if n < SETTLE_BLOCKS:
        return 0.0, math.inf
    blocks = torque_nm[len(torque_nm) - n:].reshape(SETTLE_BLOCKS, -1).mean(axis=1)
    x = np.arange(SETTLE_BLOCKS)
    residual = blocks - np.polyval(np.polyfit(x, blocks, 1), x)
    block_sd = float(np.sqrt(np.sum(residual ** 2) / (SETTLE_BLOCKS - 2)))
    half = SETTLE_BLOCKS // 2
    drift = float(np.mean(blocks[half:]) - np.mean(blocks[:half]))
    return drift, block_sd * math.sqrt(2.0 / half)


def relaxation_fit(torque_nm: np.ndarray, speed_ratio: np.ndarray, log_step: float,
                   travel_per_tick_rad: float, skip_ticks: int, relevant_nm: float
                   ) -> dict[str, float] | None:
    """The relaxation length (rad) of one segment's torque, or None if it shows none.

    The model is a first-order memory: a state x (in log speed) that relaxes over travel s,
    with length L, towards its steady value at the *measured* speed, dx/ds = -(x + r - 1)/L
    where r is ``speed_ratio`` (measured over reference speed, tick by tick), starting at
    x(0) = -``log_step`` (the speed step the segment was reached by, from a settled
    state), and a torque smooth in it: F = F_inf + S·x + B·x² (least squares: grid on L,
    linear in the rest; block means after ``skip_ticks``). Any smooth such memory relaxes
    so, whatever its law. The measured speed matters: a friction that rises as the contact
    ages slows the shaft until the speed loop catches up, and the slower shaft ages its
    contact faster, so that in closed loop the torque relaxes over less than L (by about
    S over the loop's integral gain). Accepted when the fitted change is both relevant (at
    least ``relevant_nm``) and ten times the scatter of the residual's block means, and the
    length is not at the grid's short end; a length beyond the segment's travel is
    reported as that travel with ``at_least`` set: a memory longer than the segment, still
    relaxing at its end."""
    if travel_per_tick_rad <= 0.0 or not math.isfinite(log_step) or log_step <= 0.0:
        return None
    block = max(1, len(torque_nm) // RELAXATION_SAMPLES)
    n = len(torque_nm) // block
    first = -(-skip_ticks // block)
    if n - first < 4 * SETTLE_BLOCKS:
        return None
    means = torque_nm[:n * block].reshape(n, block).mean(axis=1)
    slip = speed_ratio[:n * block].reshape(n, block).mean(axis=1) - 1.0
    step = block * travel_per_tick_rad
    span = n * step
    lengths = RELAXATION_GRID * span
    state = _memory_states(np.exp(-step / lengths), n, log_step, slip)
    start = first
    for _ in range(5):
        f = means[start:]
        k, costs, coef, a = _best_length(state[:, start:], f)
        length = float(lengths[k])
        if k > len(lengths) - 3 or length > span:
            break  # longer than the segment: fitted from its start, a lower bound
        if 0 < k < len(lengths) - 1:  # the vertex of a parabola through the three, in log L
            c0, c1, c2 = costs[k - 1:k + 2]
            curvature = c0 - 2.0 * c1 + c2
            if curvature > 0.0:
                ratio = float(lengths[k + 1] / lengths[k])
                length *= ratio ** (0.5 * (c0 - c2) / curvature)
        moved = max(first, int(RELAXATION_FIT_FROM * length / step))
        if moved > n // 2:
            return None
        if moved == start:
            break
        start = moved
    if k < 2:
        return None
    bound = k > len(lengths) - 3 or length > span
    return _accepted(f, a @ coef, float(coef[1]), span if bound else length, bound,
                     relevant_nm)


def _accepted(f: np.ndarray, model: np.ndarray, sensitivity_nm: float, length_rad: float,
              at_least: bool, relevant_nm: float) -> dict[str, float] | None:
    """:func:`relaxation_fit`'s result if the fitted change (N·m) is at least
    ``relevant_nm`` and ten times the scatter of the residual's block means, else None."""
    m = len(f) // SETTLE_BLOCKS * SETTLE_BLOCKS
    scatter = float(np.std((f - model)[len(f) - m:].reshape(SETTLE_BLOCKS, -1).mean(axis=1)))
    change = abs(float(model[0] - model[-1]))
    if change < max(relevant_nm, 10.0 * scatter):
        return None
    return {"length_rad": length_rad, "at_least": at_least, "change_nm": change,
            "scatter_nm": scatter, "sensitivity_nm": sensitivity_nm}


def _memory_states(q: np.ndarray, n: int, log_step: float, slip: np.ndarray) -> np.ndarray:
    """The memory state at each of ``n`` blocks' middles for every candidate length (its
    decay per block ``q``), from -``log_step`` towards the measured slip: exact for a speed
    held over each block, vectorised over the lengths."""
    state = np.empty((len(q), n))
    state[:, 0] = -log_step * np.sqrt(q)  # at the first block's middle
    for k in range(1, n):
        state[:, k] = q * state[:, k - 1] - (1.0 - q) * slip[k - 1]
    return state


def _best_length(states: np.ndarray, f: np.ndarray
                 ) -> tuple[int, list[float], np.ndarray, np.ndarray]:
    """The candidate whose memory state explains the block means ``f`` best (F_inf + S·x +
    B·x², least squares): (its index, every candidate's squared residual, its coefficients,
    its design matrix)."""
    costs, fits = [], []
    for x in states:
        a = np.column_stack([np.ones_like(x), x, x * x])
        coef, *_ = np.linalg.lstsq(a, f, rcond=None)
        costs.append(float(np.sum((f - a @ coef) ** 2)))
        fits.append((coef, a))
    k = int(np.argmin(costs))
    coef, a = fits[k]
    return k, costs, coef, a


def relaxation_length(points: list[dict[str, Any]]) -> float | None:
    """A direction's relaxation length (rad): the median of its points' fitted lengths; if
    none was resolved, the median of the lower bounds (points still relaxing at the end
    of their segment: the memory is at least that long); None if neither (no memory
    resolved: shorter than the loop's own transient, or no point whose torque depends on
    it)."""
    for key in ("relaxation_rad", "relaxation_at_least_rad"):
        lengths = [p[key] for p in points if p[key] is not None]
        if lengths:
            return float(np.median(lengths))
    return None
