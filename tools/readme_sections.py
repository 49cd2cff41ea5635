"""The generated sections of the project's Markdown files, and their generators.

A generated section lies between ``<!-- NAME:begin ... -->`` and ``<!-- NAME:end -->``. Its
body comes from the code (a schema, a table function) and, for measured figures, from a
recorded document in ``docs/results/`` written by the command the section names. A test
(``tests/test_docs.py``) checks that every section equals its generator's output, so a table
cannot drift from the code or from the recorded run.

    python tools/readme_sections.py              # rewrite every generated section
    python tools/readme_sections.py --check      # exit 1 if one is stale
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results"


def generated_section(text: str, name: str) -> tuple[int, int]:
    """(start, end) offsets of the body between ``<!-- NAME:begin ...-->`` and its end marker."""
    begin = text.index(f"<!-- {name}:begin")
    start = text.index("\n", begin) + 1
    return start, text.index(f"<!-- {name}:end -->")


def write_section(name: str, body: str, path: Path = README) -> None:
    """Rewrite the section ``name`` of ``path`` with ``body``."""
    text = path.read_text(encoding="utf-8")
    start, end = generated_section(text, name)
    path.write_text(text[:start] + body.strip() + "\n" + text[end:], encoding="utf-8")


def read_section(name: str, path: Path = README) -> str:
    """The current body of the section ``name`` of ``path``."""
    text = path.read_text(encoding="utf-8")
    start, end = generated_section(text, name)
    return text[start:end].strip()


def recorded(name: str) -> dict[str, Any]:
    """A recorded document of ``docs/results/`` (JSON)."""
    return json.loads((RESULTS / name).read_text(encoding="utf-8"))


def _demo_table() -> str:
    from host.report import comparison_markdown

    return comparison_markdown(recorded("demo.json"))


def _robustness_table(name: str) -> Callable[[], str]:
    """The robustness table of a recorded campaign summary (``campaign.json``)."""
    def body() -> str:
        from workbench.campaigns.report import robustness_table

        return robustness_table(recorded(name))
    return body


def _ablation_table(preset: str) -> Callable[[], str]:
    def body() -> str:
        from host.report import ablation_markdown

        document = recorded(f"ablation_{preset}.json")
        return ablation_markdown(document["square"], document["isolation"])
    return body


def _platform_files_table() -> str:
    import csv

    from workbench.campaigns.report import platform_ranges_table
    from workbench.study import CONTROLLERS, ORACLE

    rows = []
    for name in ("platform_files_cases.csv", "platform_files_still_cases.csv"):
        with (RESULTS / name).open(encoding="utf-8", newline="") as f:
            rows += list(csv.DictReader(f))
    return platform_ranges_table(rows, [*CONTROLLERS, ORACLE], ["square", "ramp", "isolation"])


TUNED_PLATFORMS = ("reference", "asymmetric", "memory")


def _tuning_table() -> str:
    """``fcpid tune`` on the embedded emulator of each platform: the figures, each with its
    difference from the in-process tuning of the same platform."""
    columns = (("speed_ultimate_gain_nm_s_per_rad", "K_u N·m·s/rad", ".4g"),
               ("speed_ultimate_period_s", "T_u ms", ".4g"), ("kp", "Kp", ".4g"),
               ("ki", "Ki", ".4g"), ("kd", "Kd", ".4g"), ("kpos", "kpos 1/s", ".4g"))
    lines = ["| platform | " + " | ".join(label for _, label, _ in columns)
             + " | wall s (drive s) |", "|---|" + "---|" * (len(columns) + 1)]
    for name in TUNED_PLATFORMS:
        doc = recorded(f"tune_{name}.json")
        cells = []
        for key, _, digits in columns:
            value = doc[key] * (1e3 if key.endswith("_period_s") else 1.0)
            cells.append(f"{value:{digits}} ({doc['difference_from_in_process_pct'][key]:+.1f} %)")
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {doc['elapsed_s']:.1f} ({doc['sim_time_s']:.1f}) |")
    return "\n".join(lines)


def _benchmarks_table() -> str:
    from workbench.bench import benchmarks_markdown

    return benchmarks_markdown(recorded("bench.json"))


def _firmware_costs_table() -> str:
    from tools.firmware_costs import table

    document = recorded("firmware_costs.json")
    parts = ", ".join(f"{name} {size}" for name, size in document["code_bytes"].items())
    return table(document["images"]) + f"\n\n.text by part, bytes: {parts}."


def _observer_costs_table() -> str:
    from tools.firmware_costs import observer_table

    return observer_table(recorded("firmware_costs.json")["observer"])


def _platform_table() -> str:
    from tools.platform_doc import platform_table

    return platform_table()


def _params_table() -> str:
    from tools.params_doc import params_table

    return params_table()


def _protocol_tables() -> str:
    from tools.spec_tables import generated

    return generated()


@dataclass(frozen=True)
class Section:
    """One generated section: where it lives and what writes its body."""

    name: str
    path: Path
    body: Callable[[], str]
    source: str  # what a reader runs to refresh what the body is made from


SECTIONS = (
    Section("demo-results", README, _demo_table,
            "fcpid demo --out out/demo; cp out/demo/report.json docs/results/demo.json"),
    Section("friction-drift", ROOT / "docs" / "campaigns.md",
            _robustness_table("friction_drift.json"),
            "fcpid campaign docs/campaigns/friction_drift.toml --out w; "
            "cp w/campaign.json docs/results/friction_drift.json"),
    Section("plant-sample", ROOT / "docs" / "campaigns.md", _robustness_table("plant_sample.json"),
            "fcpid campaign docs/campaigns/plant_sample.toml --out w; "
            "cp w/campaign.json docs/results/plant_sample.json"),
    Section("seed-spread", ROOT / "docs" / "experiments.md", _robustness_table("seed_spread.json"),
            "python tools/seed_spread.py out/demo/params.toml --seeds 10 --out w; "
            "cp w/campaign.json docs/results/seed_spread.json"),
    Section("tuning", ROOT / "docs" / "identification.md", _tuning_table,
            "fcpid tune [--platform tests/data/P_platform.toml] --json "
            "docs/results/tune_P.json, for P in reference, asymmetric, memory"),
    Section("platform-files", ROOT / "docs" / "experiments.md", _platform_files_table,
            "fcpid campaign docs/campaigns/platform_files.toml (and platform_files_still.toml) "
            "--out w; cp w/cases.csv docs/results/platform_files_cases.csv (…_still_cases.csv)"),
    Section("ablation-fcpid", ROOT / "docs" / "experiments.md", _ablation_table("fcpid"),
            "fcpid experiment square|isolation --ablation --controller fcpid "
            "--image out/demo/fcpid.fcpimg --json F; both in docs/results/ablation_fcpid.json"),
    Section("ablation-fcpid-presliding", ROOT / "docs" / "experiments.md",
            _ablation_table("fcpid_presliding"),
            "the same with --controller fcpid-presliding: docs/results/"
            "ablation_fcpid_presliding.json"),
    Section("ablation-fcpid-observer", ROOT / "docs" / "experiments.md",
            _ablation_table("fcpid_observer"),
            "the same with --controller fcpid-observer: docs/results/"
            "ablation_fcpid_observer.json"),
    Section("benchmarks", ROOT / "docs" / "benchmarks.md", _benchmarks_table,
            "fcpid bench --json docs/results/bench.json"),
    Section("firmware-costs", ROOT / "docs" / "benchmarks.md", _firmware_costs_table,
            "python tools/firmware_costs.py --json docs/results/firmware_costs.json"),
    Section("observer-costs", ROOT / "docs" / "firmware.md", _observer_costs_table,
            "python tools/firmware_costs.py --json docs/results/firmware_costs.json"),
    Section("platform-reference", ROOT / "docs" / "platform.md", _platform_table,
            "the platform schema (firmware_sim/platform/config.py)"),
    Section("params-reference", ROOT / "docs" / "controller.md", _params_table,
            "the params schema (host/params.py)"),
    Section("protocol-tables", ROOT / "protocol" / "SPEC.md", _protocol_tables,
            "the frame and service definitions (protocol/)"),
)


def section(name: str) -> Section:
    """The registered section called ``name``."""
    for s in SECTIONS:
        if s.name == name:
            return s
    raise KeyError(name)


def section_problem(s: Section) -> str | None:
    """Why section ``s`` is not current (its markers or its recorded document missing, or its
    body stale), or None."""
    try:
        current = read_section(s.name, s.path)
    except (OSError, ValueError):
        return f"no {s.name} markers in {s.path.relative_to(ROOT)}"
    try:
        body = s.body().strip()
    except OSError as exc:
        return f"cannot generate {s.name}: {exc} (from {s.source})"
    if current != body:
        return f"stale: {s.name} in {s.path.relative_to(ROOT)} (from {s.source})"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="report stale sections (exit 1) instead of rewriting them")
    args = parser.parse_args(argv)
    if args.check:
        problems = [p for p in map(section_problem, SECTIONS) if p]
        for problem in problems:
            print(problem)
        return 1 if problems else 0
    for s in SECTIONS:
        write_section(s.name, s.body(), s.path)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
