"""A campaign's table as robustness figures: statistics, win rates against PID, plots, report.

Pure presentation: reads the rows of ``cases.csv`` (:mod:`workbench.campaigns`) and writes
files into the output directory it is given. Every metric of :data:`host.report.ROWS` is
lower-is-better; a figure that was never reached (an Exp. 1 response that never settles, an
Exp. 2 search rough at its highest speed) counts as infinitely bad, and a search smooth down
to its floor as the floor (the lowest smooth speed is at most that).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from host import experiments as ex
from host.jsonio import write_atomically
from host.report import BOUND, LABELS, ROWS, _table, report_html
from workbench.study import result_key

PERCENTILES = (10.0, 90.0)
BASELINE = "pid"
UNREACHED_TEXT = {"response_time_ms": "never",
                  "lowest_smooth_speed_deg_s": f"> {ex.RAMP_SEARCH_DEG_S[1]:g} (rough)"}
"""How a figure that was never reached reads in the tables."""


def metrics_of(experiments: Sequence[str]) -> list[tuple[str, str, str, str]]:
    """The rows of :data:`host.report.ROWS` the experiments give: (experiment, key, label,
    which way is better)."""
    return [row for row in ROWS if row[0] in experiments]


def metric_value(row: Mapping[str, str], experiment: str, key: str) -> float:
    """A case's figure for the statistics: the number; the search floor for a ramp search
    smooth down to it; +inf for a figure never reached."""
    text = row.get(f"{experiment}.{key}", "")
    if text:
        return float(text)
    bound = row.get(f"{experiment}.{key.replace('_deg_s', '_at_most_deg_s')}", "")
    if key.endswith("_deg_s") and bound:
        return float(bound)
    return math.inf


def quantile(values: Sequence[float], q: float) -> float:
    """Linear-interpolated quantile (numpy's default) that stays +inf where it touches +inf:
    the median of mostly 'never' is 'never'."""
    ordered = sorted(values)
    h = (len(ordered) - 1) * q
    lo, hi = math.floor(h), math.ceil(h)
    a, b = ordered[lo], ordered[hi]
    if math.isinf(b) and hi != lo:
        return math.inf
    return a + (b - a) * (h - lo) if hi != lo else a


def statistics(rows: Sequence[Mapping[str, str]], controllers: Sequence[str],
               experiments: Sequence[str]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per controller (JSON key) and metric: cases, median, p10, p90, worst, how many never
    reached it, and against PID on the same plant and seed the share of cases better (win
    rate), equal (tie rate) and worse. Failed cases are left out."""
    ok = [r for r in rows if not r["error"]]
    pairs: dict[tuple[str, str], Mapping[str, str]] = {
        (r["plant"], r["seed"]): r for r in ok if r["controller"] == BASELINE}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for controller in controllers:
        own = [r for r in ok if r["controller"] == controller]
        entry: dict[str, dict[str, Any]] = {}
        for experiment, key, _, better in metrics_of(experiments):
            values = [metric_value(r, experiment, key) for r in own]
            stats: dict[str, Any] = {"cases": len(values)}
            if values:
                worst = max(values) if better == "lower" else min(values)
                stats.update(median=quantile(values, 0.5),
                             **{f"p{p:g}": quantile(values, p / 100) for p in PERCENTILES},
                             worst=worst, unreached=sum(math.isinf(v) for v in values))
            if controller != BASELINE and pairs:
                wins = ties = losses = 0
                for r in own:
                    base = pairs.get((r["plant"], r["seed"]))
                    if base is None:
                        continue
                    mine, theirs = (metric_value(x, experiment, key) for x in (r, base))
                    if mine == theirs or math.isclose(mine, theirs, rel_tol=1e-12):
                        ties += 1
                    elif (mine < theirs) == (better == "lower"):
                        wins += 1
                    else:
                        losses += 1
                paired = wins + ties + losses
                if paired:
                    stats.update(paired=paired, win_rate=wins / paired, tie_rate=ties / paired,
                                 loss_rate=losses / paired)
            entry[key] = stats
        out[result_key(controller)] = entry
    return out


def figure_text(value: float | None, key: str) -> str:
    if value is None:
        return "—"
    if math.isinf(value):
        return UNREACHED_TEXT.get(key, "∞")
    if key == "lowest_smooth_speed_deg_s" and value <= ex.RAMP_SEARCH_DEG_S[0]:
        return f"≤ {value:g}"
    return f"{value:.4g}"


def _unreached_as_inf(stats: Mapping[str, Any], key: str) -> float | None:
    """A statistic as :func:`statistics` made it: strict JSON (campaign.json) carries a figure
    never reached (+inf) as null, which the count of unreached cases tells from no figure."""
    value = stats.get(key)
    if value is None and stats.get("unreached"):
        return math.inf
    return value


def robustness_rows(stats: Mapping[str, Mapping[str, Mapping[str, Any]]],
                    controllers: Sequence[str], experiments: Sequence[str]
                    ) -> list[tuple[str, ...]]:
    """(metric, controller, median, p10, p90, worst, win/tie vs PID, cases) per metric and
    controller."""
    rows = []
    for _, key, label, _ in metrics_of(experiments):
        for controller in controllers:
            s = stats[result_key(controller)][key]
            if "win_rate" in s:
                versus = f"{100 * s['win_rate']:.0f} % ({100 * s['tie_rate']:.0f} % tied)"
            else:
                versus = "—"
            rows.append((label, LABELS[result_key(controller)],
                         *(figure_text(_unreached_as_inf(s, k), key)
                           for k in ("median", "p10", "p90", "worst")),
                         versus, str(s["cases"])))
    return rows


ROBUSTNESS_HEADER = ("metric", "controller", "median", "p10", "p90", "worst",
                     "better than PID (ties)", "cases")


def _range_text(values: Sequence[float], key: str) -> str:
    """``lowest–highest`` of one figure over cases, with how many never reached it."""
    reached = sorted(v for v in values if math.isfinite(v))
    never = len(values) - len(reached)
    if never and key not in UNREACHED_TEXT:
        # a figure that cannot be "never reached" is missing: its experiment did not run
        return "—" if not reached else _range_text(reached, key)
    if not reached:
        return figure_text(math.inf, key) if never else "—"
    low, high = (figure_text(v, key) for v in (reached[0], reached[-1]))
    text = low if low == high else f"{low} to {high}" if low.startswith("-") else f"{low}–{high}"
    if never:
        text += f" in {len(reached)}, {figure_text(math.inf, key)} in {never}"
    return text


def platform_ranges_table(rows: Sequence[Mapping[str, str]], controllers: Sequence[str],
                          experiments: Sequence[str]) -> str:
    """Per platform file and controller, the range of every figure over the seeds (and the
    plants drawn on that file): a campaign over several platform files, file by file."""
    metrics = metrics_of(experiments)
    ok = [r for r in rows if not r["error"]]
    platforms = list(dict.fromkeys(r["platform"] for r in ok))
    table_rows = []
    for platform in platforms:
        for controller in controllers:
            own = [r for r in ok if r["platform"] == platform and r["controller"] == controller]
            if own:
                table_rows.append((Path(platform).stem, LABELS[result_key(controller)],
                                   *(_range_text([metric_value(r, e, k) for r in own], k)
                                     for e, k, _, _ in metrics), str(len(own))))
    return _table(("platform", "controller", *(label for _, _, label, _ in metrics), "cases"),
                  table_rows)


def robustness_table(summary: Mapping[str, Any]) -> str:
    """The robustness table of a campaign summary (``campaign.json``) in Markdown."""
    return _table(ROBUSTNESS_HEADER, robustness_rows(summary["statistics"],
                                                     summary["controllers"],
                                                     summary["experiments"]))


# -- plots ---------------------------------------------------------------------------------
def _finite(values: Sequence[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def plot_against(rows: Sequence[Mapping[str, str]], parameter: str, controllers: Sequence[str],
                 experiments: Sequence[str], path: Path) -> Path:
    """Each metric against one plant parameter: per controller the median over the other
    cases at each value, with the 10-90 % band."""
    metrics = metrics_of(experiments)
    fig, axes = plt.subplots(len(metrics), 1, figsize=(8, 2.6 * len(metrics)),
                             constrained_layout=True, squeeze=False, sharex=True)
    ok = [r for r in rows if not r["error"] and r.get(parameter, "") != ""]
    xs = sorted({float(r[parameter]) for r in ok})
    for ax, (experiment, key, label, _) in zip(axes[:, 0], metrics, strict=True):
        for number, controller in enumerate(controllers):
            med, lo, hi, x_used = [], [], [], []
            for x in xs:
                values = _finite([metric_value(r, experiment, key) for r in ok
                                  if r["controller"] == controller and float(r[parameter]) == x])
                if values:
                    x_used.append(x)
                    med.append(float(np.median(values)))
                    lo.append(float(np.percentile(values, PERCENTILES[0])))
                    hi.append(float(np.percentile(values, PERCENTILES[1])))
            if x_used:
                name = LABELS[result_key(controller)]
                colour = f"C{number}"  # one colour per controller in every panel
                ax.plot(x_used, med, marker="o", ms=3, lw=1.2, label=name, color=colour,
                        ls=":" if result_key(controller) == BOUND else "-")
                ax.fill_between(x_used, lo, hi, color=colour, alpha=0.15)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel(parameter)
    fig.suptitle(f"median and 10–90 % of the cases against {parameter} (figures never reached "
                 "left out)", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_histograms(rows: Sequence[Mapping[str, str]], controllers: Sequence[str],
                    experiments: Sequence[str], path: Path) -> Path:
    """A histogram of each metric per controller (never reached: counted in the legend)."""
    metrics = metrics_of(experiments)
    fig, axes = plt.subplots(len(metrics), 1, figsize=(8, 2.6 * len(metrics)),
                             constrained_layout=True, squeeze=False)
    ok = [r for r in rows if not r["error"]]
    for ax, (experiment, key, label, _) in zip(axes[:, 0], metrics, strict=True):
        per = {c: [metric_value(r, experiment, key) for r in ok if r["controller"] == c]
               for c in controllers}
        finite = _finite([v for values in per.values() for v in values])
        bins = np.histogram_bin_edges(finite, bins=30) if finite else 10
        for number, (controller, values) in enumerate(per.items()):
            never = sum(math.isinf(v) for v in values)
            name = LABELS[result_key(controller)] + (f" ({never} never)" if never else "")
            ax.hist(_finite(values), bins=bins, histtype="step", lw=1.3, label=name,
                    color=f"C{number}")
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("cases", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_plots(rows: Sequence[Mapping[str, str]], parameters: Sequence[str],
                controllers: Sequence[str], experiments: Sequence[str], out_dir: Path
                ) -> list[Path]:
    """The histograms, and the metrics against every parameter that takes several values."""
    paths = [plot_histograms(rows, controllers, experiments, out_dir / "histograms.png")]
    for parameter in parameters:
        if len({r[parameter] for r in rows}) > 1:
            name = "against_" + parameter.replace(".", "_") + ".png"
            paths.append(plot_against(rows, parameter, controllers, experiments,
                                      out_dir / name))
    return paths


# -- the report ----------------------------------------------------------------------------
def report_markdown(summary: Mapping[str, Any], rows: Sequence[Mapping[str, str]],
                    plots: Sequence[Path]) -> str:
    """The campaign report: what ran, the robustness table, failures, images, plots."""
    controllers, experiments = summary["controllers"], summary["experiments"]
    parts = [f"# fcpid campaign: {summary['name']}", ""]
    parts.append(
        f"{summary['cases']} cases: {summary['plants']} plants × {len(controllers)} "
        f"controllers × {summary['seeds']} seeds, experiments {', '.join(experiments)}; "
        f"image {summary['image']}. {summary['failed']} failed. "
        f"{summary['sim_time_s']:.0f} s simulated; this run: {summary['ran']} cases in "
        f"{summary['elapsed_s']:.1f} s on {summary['workers']}"
        + (f", {summary['reused']} already in the table" if summary["reused"] else "") + ".")
    parts += ["", "Every case is one co-simulation from a restarted axis (the experiments in "
              "the order above, seeds drawn from the case's seed as the emulator's rig "
              "draws them). Lower is better in every row; the percentiles and the worst "
              "case are over the plants and seeds. \"Better than PID\" compares each case "
              "with the PID case of the same plant and seed."]
    parts += ["", "## Robustness", "",
              robustness_table(summary)]
    if len({r["platform"] for r in rows}) > 1:
        parts += ["", "## Per platform file (ranges over the seeds)", "",
                  platform_ranges_table(rows, controllers, experiments)]
    if result_key(BOUND) in summary["statistics"]:
        parts += ["", "The oracle is not a controller: the PID baseline plus the plant's own "
                  "friction of the previous control period, the bound for any compensation."]
    identified = {k: v for k, v in summary["images"].items() if "identified" in v}
    if identified:
        parts += ["", "## Identification per image (identified, truth)", "",
                  _table(("image", "direction", "f_max N·m", "f_k N·m", "ω_s rad/s",
                          "m_v N·m·s/rad"),
                         [(name, d, *(f"{info['identified'][d][k]:.4g} "
                                      f"({info['truth'][d][k]:.4g})"
                                      for k in ("f_max", "f_k", "omega_s", "m_v")))
                          for name, info in identified.items() for d in ("cw", "ccw")])]
    failures = [r for r in rows if r["error"]]
    if failures:
        by_error: dict[str, list[Mapping[str, str]]] = {}
        for r in failures:
            by_error.setdefault(r["error"], []).append(r)
        parts += ["", f"## Failed cases ({len(failures)})", "",
                  _table(("error", "cases", "plants", "controllers"),
                         [(error.replace("|", "/"), str(len(group)),
                           ", ".join(dict.fromkeys(r["plant"] for r in group)),
                           ", ".join(dict.fromkeys(r["controller"] for r in group)))
                          for error, group in by_error.items()]),
                  "", "Every failed case is in cases.csv with its error."]
    if plots:
        parts += ["", "## Plots", ""]
        parts += [f"![{p.stem}]({p.name})" for p in plots]
    return "\n".join(parts) + "\n"


def write_report(summary: Mapping[str, Any], rows: Sequence[Mapping[str, str]],
                 parameters: Sequence[str], out_dir: Path) -> list[Path]:
    """report.md, report.html (plots inline) and the PNGs; returns the plots."""
    plots = write_plots(rows, parameters, summary["controllers"], summary["experiments"],
                        out_dir)
    markdown = report_markdown(summary, rows, plots)
    write_atomically(out_dir / "report.md", markdown)
    write_atomically(out_dir / "report.html",
                     report_html(markdown, out_dir, title=f"fcpid campaign: {summary['name']}"))
    return plots
