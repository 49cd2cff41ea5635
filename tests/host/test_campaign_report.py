"""The campaign report's tables, from live statistics and from campaign.json."""

from __future__ import annotations

import json
import math

from host.campaign_report import robustness_table, statistics
from host.jsonio import json_safe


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
