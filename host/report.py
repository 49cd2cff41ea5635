"""Plots like the paper's Figs. 3-8 and the PID-vs-FCPID report (Markdown and HTML).

Pure presentation: everything here reads results and traces produced elsewhere and writes
files into the output directory it is given.
"""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from rich.table import Table

from host import experiments as ex
from host.metrics import RESPONSE_BAND_RAD_S, SMOOTH_LIMIT_RAD
from host.sequence import RunTrace

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
LABELS = {"pid": "PID", "fcpid": "FCPID", "fcpid_presliding": "FCPID + pre-sliding",
          "fcpid_observer": "FCPID + observer", "oracle": "oracle (bound)"}
"""Every controller a report can show, in table order; the bound last."""
BOUND = "oracle"
"""The emulator's oracle compensation: reported beside the controllers, never ranked."""

PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "square": {
        "steady_state_error_deg_s": {"pid": "obvious error", "fcpid": "≤ 0.05"},
        "response_time_ms": {"pid": "—", "fcpid": "< 15"},
        "overshoot_pct": {"pid": "large", "fcpid": "no big overshoot"},
    },
    "ramp": {"lowest_smooth_speed_deg_s": {"pid": 0.0328, "fcpid": 0.0043}},
    "isolation": {
        "max_error_deg": {"pid": 0.125, "fcpid": "< 0.08"},
        "isolation_db": {"pid": -38.1, "fcpid": -44.7},
    },
}
"""The paper's figures (§5). Its two FCPID isolation numbers disagree: 0.08° of 10° is
-41.9 dB, not -44.7 dB."""

ROWS = (
    ("square", "steady_state_error_deg_s", "Exp. 1 steady-state error (°/s)", "lower"),
    ("square", "response_time_ms", "Exp. 1 response time (ms)", "lower"),
    ("square", "overshoot_pct", "Exp. 1 overshoot (%)", "lower"),
    ("ramp", "lowest_smooth_speed_deg_s", "Exp. 2 lowest smooth speed (°/s)", "lower"),
    ("isolation", "max_error_deg", "Exp. 3 max error (°)", "lower"),
    ("isolation", "isolation_db", "Exp. 3 isolation (dB)", "lower"),
)
"""(experiment, key, label, which way is better) for the comparison table."""


UNIT_SUFFIXES = ("_deg_s", "_ms", "_pct", "_deg", "_db")


def reason_key(key: str) -> str:
    """Where the reason for a missing figure sits: ``response_time_ms`` ->
    ``response_time_reason``."""
    for suffix in UNIT_SUFFIXES:
        if key.endswith(suffix):
            return key.removesuffix(suffix) + "_reason"
    return key + "_reason"


def figure_value(results: dict[str, Any], experiment: str, key: str, controller: str
                 ) -> tuple[float | None, str]:
    """(value or None, text for the table: the number, or the reason it is missing)."""
    entry = results.get(experiment, {}).get(controller)
    if entry is None:
        return None, "not run"
    value = entry.get(key)
    if value is None:
        bound = entry.get(key.replace("_deg_s", "_at_most_deg_s"))
        if bound is not None:
            return None, f"≤ {bound:g} (search floor)"
        reason = entry.get(reason_key(key), "")
        return None, f"n/a ({reason})" if reason else "n/a"
    return float(value), f"{value:.4g}"


def controllers_in(results: dict[str, Any]) -> list[str]:
    """The controllers the results hold, in the order of :data:`LABELS` (the bound last)."""
    present = {c for experiment, _, _, _ in ROWS
               for c in results.get(experiment, {}) if c in LABELS}
    return [c for c in LABELS if c in present]


def best(results: dict[str, Any], experiment: str, key: str,
         controllers: list[str] | None = None) -> str:
    """The label of the controller with the lowest figure (lower is better in every row),
    'tie', or '?' when a figure is missing. The oracle is a bound, not a contender. A bound
    at the search floor beats any measured figure above it; two such bounds cannot be told
    apart ('?')."""
    names = [c for c in (controllers or controllers_in(results)) if c != BOUND]
    bound_key = key.replace("_deg_s", "_at_most_deg_s")
    values = []
    for name in names:
        value, _ = figure_value(results, experiment, key, name)
        at_most = (results.get(experiment, {}).get(name, {}).get(bound_key)
                   if bound_key != key else None)
        if value is None and at_most is None:
            return "?"
        values.append((value if value is not None else at_most, value is None, name))
    if not values:
        return "?"
    lowest = min(v for v, _, _ in values)
    winners = [(bound, name) for v, bound, name in values
               if math.isclose(v, lowest, rel_tol=1e-9)]
    if len(winners) > 1:
        return "?" if all(bound for bound, _ in winners) else "tie"
    return LABELS[winners[0][1]]


def comparison_header(results: dict[str, Any]) -> tuple[str, ...]:
    """Column titles of :func:`comparison_rows`."""
    return ("metric", *(LABELS[c] for c in controllers_in(results)), "paper PID",
            "paper FCPID", "best")


def comparison_rows(results: dict[str, Any]) -> list[tuple[str, ...]]:
    """(label, each controller's figure, paper PID, paper FCPID, best) for every metric."""
    controllers = controllers_in(results)
    rows = []
    for experiment, key, label, _ in ROWS:
        paper = PAPER[experiment][key]
        rows.append((label, *(figure_value(results, experiment, key, c)[1] for c in controllers),
                     str(paper["pid"]), str(paper["fcpid"]),
                     best(results, experiment, key, controllers)))
    return rows


def comparison_table(results: dict[str, Any], platform: str | None = None) -> Table:
    """:func:`comparison_rows` as the table ``fcpid demo`` prints; ``platform``: the platform
    TOML the results were measured on (None: the reference platform)."""
    table = Table(title=f"the controllers against the paper (emulated "
                        f"{platform or 'reference platform'})")
    for col in comparison_header(results):
        table.add_column(col)
    for row in comparison_rows(results):
        table.add_row(*row)
    return table


# -- plots ---------------------------------------------------------------------------------
def plot_square(run: RunTrace, controller: str, path: Path) -> Path:
    """Fig. 3/4: speed output against the square-wave reference; (b) one reversal; (c) the
    same half-period scaled to the ±0.05 °/s band, with the window the steady-state error is
    taken over (its second half) marked, so the band stays readable whatever the overshoot."""
    t = run.t_s
    fig, (ax, zoom, band_ax) = plt.subplots(3, 1, figsize=(9, 9), constrained_layout=True)
    for a in (ax, zoom, band_ax):
        a.plot(t, np.degrees(run.reference_rad_s), "k--", lw=1, label="reference")
        a.plot(t, np.degrees(run.measured_rad_s), lw=0.8, label="gyro speed")
        a.set_xlabel("time (s)")
        a.set_ylabel("speed (°/s)")
        a.grid(alpha=0.3)
    ax.set_title(f"(a) {LABELS[controller]} low-speed tracking, ±{ex.SQUARE_AMPLITUDE_DEG_S} °/s, "
                 f"{ex.SQUARE_PERIOD_S * 1e3:.0f} ms")
    ax.legend(loc="upper right")
    edge = 2 * ex.SQUARE_PERIOD_S  # a rising edge after the excluded first period
    half = ex.SQUARE_PERIOD_S / 2
    band = math.degrees(RESPONSE_BAND_RAD_S)
    amp = ex.SQUARE_AMPLITUDE_DEG_S
    zoom.set_xlim(edge - 0.03, edge + 0.15)
    band_ax.set_xlim(edge - 0.01, edge + half + 0.01)
    band_ax.set_ylim(amp - 4 * band, amp + 4 * band)
    for a in (zoom, band_ax):
        a.axhspan(amp - band, amp + band, color="g", alpha=0.12, label="±0.05 °/s")
    band_ax.axvspan(edge + half / 2, edge + half, color="tab:orange", alpha=0.12,
                    label="steady-state error window")
    zoom.set_title("(b) partial enlarged picture: one reversal")
    band_ax.set_title("(c) the same half-period at the scale of the ±0.05 °/s band")
    zoom.legend(loc="lower right")
    band_ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_friction_estimate(run: RunTrace, controller: str, path: Path) -> Path:
    """The controller's friction compensation (look-up feed-forward plus the observer's
    estimate, as telemetry A carries it) beside the plant's true friction, which only the
    emulator knows (a co-simulated run): the whole square wave and one reversal."""
    if run.friction_nm is None:
        raise ValueError("the true friction is known only on a co-simulated run")
    t = run.t_s
    fig, (ax, zoom) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    for a in (ax, zoom):
        a.plot(t, run.friction_nm, lw=0.8, color="tab:red", label="true friction (emulator)")
        a.plot(t, run.feedforward_nm, lw=0.8, color="tab:blue",
               label="compensation (feed-forward + estimate)")
        a.set_xlabel("time (s)")
        a.set_ylabel("torque (N·m)")
        a.grid(alpha=0.3)
    ax.set_title(f"(a) {LABELS[controller]}: friction and its compensation, Exp. 1")
    ax.legend(loc="upper right", fontsize=8)
    edge = 2 * ex.SQUARE_PERIOD_S
    zoom.set_xlim(edge - 0.01, edge + 0.06)
    zoom.set_title("(b) one reversal: the pre-sliding spring and the estimate")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ramp(search: ex.SmoothSpeedSearch, controller: str, path: Path) -> Path:
    """Fig. 5/6: position output of slope tracking; the error at the speeds around the
    smooth limit (the lowest smooth one and the fastest rough one tried)."""
    smooth = sorted(v for v, r in search.runs.items() if r.smooth)
    rough = sorted(v for v, r in search.runs.items() if not r.smooth)
    shown = [v for v in (smooth[0] if smooth else None, rough[-1] if rough else None)
             if v is not None]
    fig, (ax, err) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    for v in shown:
        r = search.runs[v]
        t = r.run.t_s
        tag = "smooth" if r.smooth else "not smooth"
        ax.plot(t, r.run.inertial_angle_rad * ARCSEC_PER_RAD, lw=0.9,
                label=f"{v:.4g} °/s output ({tag})")
        ax.plot(t, r.target_rad * ARCSEC_PER_RAD, "k--", lw=0.6)
        err.plot(t, (r.run.inertial_angle_rad - r.target_rad) * ARCSEC_PER_RAD, lw=0.8,
                 label=f"{v:.4g} °/s: max {r.max_error_rad * ARCSEC_PER_RAD:.1f}″ after settling")
    limit = SMOOTH_LIMIT_RAD * ARCSEC_PER_RAD
    err.axhline(limit, color="r", lw=0.8, ls=":")
    err.axhline(-limit, color="r", lw=0.8, ls=":", label="±10″")
    err.axvline(ex.RAMP_SETTLE_S, color="grey", lw=0.8, ls="--")
    ax.set_title(f"{LABELS[controller]} slope tracking position output (dashed: θ_r = v·t)")
    ax.set_ylabel("inertial angle (″)")
    err.set_ylabel("position error (″)")
    for a in (ax, err):
        a.set_xlabel("time (s)")
        a.grid(alpha=0.3)
        if shown:
            a.legend(loc="upper left", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_isolation(result: ex.IsolationResult, controller: str, path: Path) -> Path:
    """Fig. 7/8: the payload's inertial angle while the base moves, and a zoom on the peak."""
    run = result.run
    t = run.t_s
    angle = np.degrees(run.inertial_angle_rad)
    fig, (ax, zoom) = plt.subplots(2, 1, figsize=(9, 6.5), constrained_layout=True)
    ax.plot(t, angle, lw=0.8, label="inertial angle")
    ax.set_ylabel("inertial angle (°)")
    twin = ax.twinx()
    twin.plot(t, np.degrees(run.base_angle_rad), color="grey", lw=0.6, alpha=0.6,
              label="base angle (right axis)")
    twin.set_ylabel("base angle (°)", color="grey")
    ax.axvline(result.settle_ticks * run.period_s, color="grey", lw=0.8, ls="--",
               label="end of settling: the max error is taken after it")
    handles = ax.get_legend_handles_labels()
    twin_handles = twin.get_legend_handles_labels()
    ax.legend(handles[0] + twin_handles[0], handles[1] + twin_handles[1], loc="upper right",
              fontsize=8)
    ax.set_title(f"{LABELS[controller]} disturbance isolation: max "
                 f"{math.degrees(result.max_error_rad):.4g}° → {result.isolation_db:.1f} dB")
    settle = result.settle_ticks
    peak = settle + int(np.argmax(np.abs(run.inertial_angle_rad[settle:])))
    zoom.plot(t, angle * 3600.0, lw=0.9)
    zoom.set_xlim(t[peak] - 0.05, t[peak] + 0.05)
    zoom.set_ylabel("inertial angle (″)")
    zoom.set_title("partial enlarged picture: the largest error")
    for a in (ax, zoom):
        a.set_xlabel("time (s)")
        a.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(traces: dict[str, dict[str, Any]], out_dir: Path) -> list[Path]:
    """Every plot for ``traces[experiment][controller]`` (the second value of DriveLab.run)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plotters = {"square": plot_square, "ramp": plot_ramp, "isolation": plot_isolation}
    paths = []
    for experiment, by_controller in traces.items():
        for controller, trace in by_controller.items():
            paths.append(plotters[experiment](trace, controller,
                                              out_dir / f"{experiment}_{controller}.png"))
    return paths


# -- report --------------------------------------------------------------------------------
def _table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


STUDY_FIRST_COLUMN = {"ablation": "removed"}


def study_table(study: str, rows: dict[str, dict[str, Any]]) -> str:
    """A Markdown table of one experiment's figures per variant of ``study`` (the ablation):
    every numeric (or missing) figure is a column."""
    first = next(iter(rows.values()))
    keys = tuple(k for k, v in first.items() if v is None or isinstance(v, (int, float)))

    def cell(entry: dict[str, Any], key: str) -> str:
        value = entry.get(key)
        return "n/a" if value is None else f"{value:.4g}"
    return _table((STUDY_FIRST_COLUMN[study], *keys),
                  [(name, *(cell(e, k) for k in keys)) for name, e in rows.items()])


def comparison_markdown(results: dict[str, Any]) -> str:
    """The controllers against the paper as a Markdown table: the demo report's, and the
    README's (generated from a recorded demo document)."""
    return _table(comparison_header(results), comparison_rows(results))


def ablation_markdown(square: dict[str, Any], isolation: dict[str, Any]) -> str:
    """The ablation of one preset as a Markdown table, from the documents of ``fcpid
    experiment square --ablation`` and ``... isolation --ablation``: per variant (the preset
    whole, then without each addition) the Exp. 1 error (°/s) and overshoot (%) and the Exp. 3
    isolation (dB)."""
    def number(value: float | None, digits: str) -> str:
        return "n/a" if value is None else format(value, digits)

    rows = []
    for variant, figures in square["ablation"].items():
        removed = "nothing" if variant.startswith("none") else variant
        iso = isolation["ablation"].get(variant, {})
        rows.append((removed, number(figures.get("steady_state_error_deg_s"), ".3f"),
                     number(figures.get("overshoot_pct"), ".1f"),
                     number(iso.get("isolation_db"), ".1f")))
    name = LABELS[square["controller"].replace("-", "_")]
    return _table((f"{name} without", "Exp. 1 error °/s", "overshoot %", "Exp. 3 dB"), rows)


def report_markdown(results: dict[str, Any], plots: list[Path]) -> str:
    """The demo report: identification, the comparison table, notes, plots."""
    ident = results.get("identification", {})
    parts = ["# fcpid demo: PID, FCPID, FCPID with pre-sliding and with the friction observer "
             "on the emulated platform", ""]
    parts.append(f"Seed {results.get('seed')}; {results.get('sim_time_s', 0):.1f} s simulated in "
                 f"{results.get('elapsed_s', 0):.1f} s. Every experiment ran on the drive as a "
                 "sequencer programme over the bus; metrics come from the drive's telemetry and "
                 "the emulator's true inertial angle (RIG_TRUTH).")
    if ident:
        parts += ["", "## Identified friction (paper §3.2)", ""]
        rows = []
        for d in ("cw", "ccw"):
            r = ident.get(d, {})
            truth = ident.get("truth", {}).get(d, {})
            rows.append((d, *(f"{r.get(k, float('nan')):.4g}"
                              + (f" ({truth[k]:.4g})" if k in truth else "")
                              for k in ("f_max", "f_k", "omega_s", "m_v"))))
        parts.append(_table(("direction", "f_max N·m (truth)", "f_k N·m (truth)",
                             "ω_s rad/s (truth)", "m_v N·m·s/rad (truth)"), rows))
        if "lambda_j" in ident:
            parts.append(f"\nλ_J = {ident['lambda_j']:.4g} s·√(N·m), f_yh = {ident.get('f_yh')}")
        presliding = ident.get("presliding")
        if presliding:
            truth = ident.get("truth", {}).get("presliding", {})
            rows = []
            for d in ("cw", "ccw"):
                p, t = presliding[d], truth.get(d, {})
                dahl = p.get("dahl") or {}

                def cell(value: float | None, true: float | None, scale: float = 1.0) -> str:
                    if value is None:
                        return "n/a"
                    return f"{value * scale:.4g}" + (f" ({true * scale:.4g})"
                                                     if true is not None else "")
                rows.append((d, cell(p["stiffness_nm_per_rad"], t.get("stiffness_nm_per_rad")),
                             cell(p["range_rad"], t.get("range_rad"), 1e6),
                             cell(p["breakaway_displacement_rad"], None, 1e6),
                             f"{dahl['exponent']:.2f}" if dahl else "n/a",
                             cell(ident.get("memory_relaxation_rad", {}).get(d),
                                  t.get("memory_slip_rad"), 1e3)))
            parts += ["", "Pre-sliding and memory (the pre-sliding feed-forward's design):", "",
                      _table(("direction", "stiffness N·m/rad (truth)", "range µrad (truth)",
                              "breakaway travel µrad", "Dahl exponent",
                              "memory mrad (truth)"), rows)]
    parts += ["", "## The controllers against the paper (§5)", "",
              comparison_markdown(results)]
    parts += ["", "The paper's FCPID isolation figures disagree with each other: 0.08° of 10° "
              "is −41.9 dB, not −44.7 dB. Lower is better in every row."]
    if BOUND in controllers_in(results):
        parts += ["", "The oracle is not a controller: the PID baseline with the emulator "
                  "adding the plant's own friction torque of the previous control period to "
                  "every command. It is the bound for any friction compensation on this "
                  "plant, so each controller's figures can be read against what perfect "
                  "friction knowledge gets."]
    if plots:
        parts += ["", "## Plots", ""]
        parts += [f"![{p.stem}]({p.name})" for p in plots]
    return "\n".join(parts) + "\n"


def report_html(markdown: str, out_dir: Path, title: str = "fcpid demo report") -> str:
    """The Markdown report as one self-contained HTML page (plots inline)."""
    from markdown_it import MarkdownIt

    body = MarkdownIt("commonmark").enable("table").render(markdown)

    def inline(match: re.Match[str]) -> str:
        path = out_dir / match.group(1)
        if not path.exists():
            return match.group(0)
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        return f'src="data:image/png;base64,{data}"'

    body = re.sub(r'src="([^"]+\.png)"', inline, body)
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:.25em .6em}"
             "img{max-width:100%}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
            f"</title><style>{style}</style></head><body>{body}</body></html>\n")
