"""``fcpid telemetry record`` and ``fcpid monitor``: capture and watch a drive's cyclic frames.

Durations are counted in telemetry ticks (the drive's tick counter), never by the host clock;
the wall clock only bounds how long we wait for them.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from host.client import TELEMETRY_COLUMNS, CyclicReader

TRACE_SUFFIXES = (".blf", ".asc", ".log")


def record(bus: can.BusABC, node_id: int, ticks: int, trace_path: Path,
           period_s: float = 1e-3, progress: Callable[[int], None] | None = None,
           wall_timeout_s: float | None = None,
           notifier: can.Notifier | None = None) -> dict[str, Any]:
    """Record every frame to ``trace_path`` (python-can format by suffix) until ``ticks``
    telemetry ticks of ``node_id`` arrived; write the decoded CSV beside it. ``notifier``: the
    bus's existing notifier (python-can allows one per bus), e.g. a DriveClient's."""
    if trace_path.suffix not in TRACE_SUFFIXES:
        raise ValueError(f"{trace_path}: trace format by suffix, one of {TRACE_SUFFIXES}")
    trace_path.parent.mkdir(parents=True, exist_ok=True)
    reader = CyclicReader(node_id)
    reader.keep_samples = True
    logger = can.Logger(str(trace_path))
    own = notifier is None
    if own:
        notifier = can.Notifier(bus, [logger, reader], timeout=0.05)
    else:
        notifier.add_listener(logger)
        notifier.add_listener(reader)
    timeout = wall_timeout_s if wall_timeout_s is not None else 10.0 + 20 * ticks * period_s
    start = time.monotonic()
    try:
        while reader.telemetry_ticks < ticks:
            if time.monotonic() - start > timeout:
                break
            time.sleep(0.02)
            if progress:
                progress(min(reader.telemetry_ticks, ticks))
    finally:
        if own:
            notifier.stop()  # also stops (flushes and closes) the logger, as python-can does
        else:
            notifier.remove_listener(logger)
            notifier.remove_listener(reader)
            logger.stop()
    with reader.lock:
        rows = reader.rows[:ticks]
        lost = reader.lost_ticks
        counts = dict(reader.counts)
    csv_path = trace_path.with_suffix(".csv")
    columns = ["tick", *TELEMETRY_COLUMNS.values()]
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in columns})
    return {"trace": str(trace_path), "csv": str(csv_path), "ticks": len(rows),
            "ticks_requested": ticks, "lost_ticks": lost, "frames": counts,
            "complete": len(rows) >= ticks and lost == 0,
            "wall_s": time.monotonic() - start}
