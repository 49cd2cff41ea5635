"""The campaign report's tables, from live statistics and from campaign.json."""

from __future__ import annotations

import json
import math

from host.jsonio import json_safe
from workbench.campaigns.report import robustness_table, statistics


def _rows() -> list[dict[str, str]]:
    rows = []
    for seed in ("1", "2", "3"):
        for controller, response in (("pid", ""), ("fcpid", "12.0")):
            rows.append({"plant": "0", "seed": seed, "controller": controller, "error": "",
                         "square.steady_state_error_deg_s": "0.15",
                         "square.response_time_ms": response, "square.overshoot_pct": "20"})
    return rows


def test_a_figure_never_reached_reads_never_from_campaign_json_too() -> None:
    """Strict JSON carries +inf as null: the table from campaign.json must still say never,
    not that there is no figure."""
    stats = statistics(_rows(), ["pid", "fcpid"], ["square"])
    assert math.isinf(stats["pid"]["response_time_ms"]["median"])
    summary = {"statistics": stats, "controllers": ["pid", "fcpid"], "experiments": ["square"]}
    recorded = json.loads(json.dumps(json_safe(summary), allow_nan=False))
    assert recorded["statistics"]["pid"]["response_time_ms"]["median"] is None
    for table in (robustness_table(summary), robustness_table(recorded)):
        pid_row = next(line for line in table.splitlines()
                       if line.startswith("| Exp. 1 response time (ms) | PID |"))
        assert pid_row.split(" | ")[2:6] == ["never"] * 4
        fcpid_row = next(line for line in table.splitlines()
                         if line.startswith("| Exp. 1 response time (ms) | FCPID |"))
        assert fcpid_row.split(" | ")[2] == "12"


def test_the_per_platform_table_gives_each_files_ranges() -> None:
    from workbench.campaigns.report import platform_ranges_table

    rows = _rows()
    for r in rows[:2]:
        r["platform"] = "reference"
    for r, error in zip(rows[2:], ("0.25", "0.3", "0.1", "0.2"), strict=True):
        r["platform"] = "../../tests/data/memory_platform.toml"
        r["square.steady_state_error_deg_s"] = error
    table = platform_ranges_table(rows, ["pid", "fcpid"], ["square"]).splitlines()
    assert table[2].startswith("| reference | PID | 0.15 | never | 20 |")
    assert table[4] == "| memory_platform | PID | 0.1–0.25 | never | 20 | 2 |"
    assert table[5].startswith("| memory_platform | FCPID | 0.2–0.3 | 12 |")
