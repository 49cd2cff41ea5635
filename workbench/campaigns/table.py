"""The results table ``cases.csv``: cells written exactly, rows appended as cases finish."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from host.jsonio import write_atomically
from workbench.campaigns.model import CampaignError, CampaignSpec, Case


def cell(value: Any) -> str:
    """A table cell: floats exactly (shortest round-trip repr), None as empty."""
    if value is None:
        return ""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return repr(value)
    return str(value)


def case_row(spec: CampaignSpec, case: Case, result: Mapping[str, Any]) -> dict[str, str]:
    """The table row of a finished case."""
    plant = spec.plants[case.plant]
    row = {"case": str(case.index), "plant": str(plant.index), "platform": plant.platform_name,
           **{name: cell(plant.parameters[name]) for name in spec.parameter_names},
           "controller": case.controller, "seed": str(case.seed)}
    figures = result.get("figures", {})
    row.update({column: cell(figures.get(column)) for column in spec.figure_columns})
    row["sim_time_s"] = cell(result.get("sim_time_s"))
    row["error"] = result.get("error", "")
    return row


class CaseTable:
    """``cases.csv``: one row per finished case, appended as it finishes (completion order),
    rewritten in case order when the campaign is complete."""

    def __init__(self, path: Path, header: list[str]) -> None:
        self.path = path
        self.header = header

    def load(self) -> dict[int, dict[str, str]]:
        """The rows already recorded, by case (the last row of a case wins: a retried case).
        A row cut short by a kill is dropped, and the file truncated to its last whole row."""
        if not self.path.exists():
            return {}
        data = self.path.read_bytes()
        whole = data[:data.rfind(b"\n") + 1]
        if len(whole) != len(data):
            with self.path.open("r+b") as fh:
                fh.truncate(len(whole))
        reader = csv.reader(io.StringIO(whole.decode("utf-8"), newline=""))
        header = next(reader, None)
        if header is None:
            return {}
        if header != self.header:
            raise CampaignError(f"{self.path}: its columns are not this campaign's")
        rows = {}
        for values in reader:
            if len(values) == len(header) and values[0].isdigit():
                rows[int(values[0])] = dict(zip(header, values, strict=True))
        return rows

    def append(self, row: Mapping[str, str]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        buffer = io.StringIO(newline="")
        writer = csv.writer(buffer, lineterminator="\n")
        if new:
            writer.writerow(self.header)
        writer.writerow([row[c] for c in self.header])
        with self.path.open("a", encoding="utf-8", newline="") as fh:
            fh.write(buffer.getvalue())  # one write per row: a kill leaves whole rows
            fh.flush()

    def rewrite(self, rows: Mapping[int, Mapping[str, str]]) -> None:
        """The finished table: every row in case order (atomically replaced)."""
        buffer = io.StringIO(newline="")
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.header)
        for index in sorted(rows):
            writer.writerow([rows[index][c] for c in self.header])
        write_atomically(self.path, buffer.getvalue())

