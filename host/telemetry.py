"""``fcpid telemetry record`` and ``fcpid monitor``: capture and watch a drive's cyclic frames.

Durations are counted in the drive's ticks (the tick counter its telemetry carries), never by
the host clock; the wall clock only bounds how long we wait for them. The drive sends a sample
every ``divider`` ticks (4 by default, announced in its heartbeat); ``--full-rate`` asks it for
every tick while recording (:func:`recording_schedule`).
"""

from __future__ import annotations

import csv
import io
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from host.client import BusLink, DriveClient
from host.cyclic import TELEMETRY_COLUMNS, CyclicReader
from host.jsonio import write_atomically
from protocol.frames import TELEMETRY_FRAMES
from protocol.uds import Did

FRAME_LETTERS = "".join(frame.name.removeprefix("TELEMETRY_") for frame in TELEMETRY_FRAMES)
"""``ABCD``: the letter of frame i of :data:`protocol.frames.TELEMETRY_FRAMES`, which is bit i
of the DID TELEMETRY_FRAMES mask."""

TRACE_SUFFIXES = (".blf", ".asc", ".log")


def record(bus: can.BusABC, node_id: int, ticks: int, trace_path: Path,
           period_s: float = 1e-3, progress: Callable[[int], None] | None = None,
           wall_timeout_s: float | None = None,
           notifier: can.Notifier | None = None) -> dict[str, Any]:
    """Record every frame to ``trace_path`` (python-can format by suffix) until the telemetry
    of ``node_id`` spans ``ticks`` drive ticks; write the decoded CSV (one row per sample)
    beside it. ``notifier``: the bus's existing notifier (python-can allows one per bus), e.g.
    a DriveClient's."""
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
    link = BusLink()
    notifier.add_listener(link)
    try:
        while reader.span_ticks < ticks:
            if time.monotonic() - start > timeout:
                break
            link.check()
            time.sleep(0.02)
            if progress:
                progress(min(reader.span_ticks, ticks))
    finally:
        if own:
            notifier.stop()  # also stops (flushes and closes) the logger, as python-can does
        else:
            for listener in (logger, reader, link):
                notifier.remove_listener(listener)
            logger.stop()
    with reader.lock:
        end = (reader.first_tick or 0) + ticks
        rows = [row for row in reader.rows if row["tick"] < end]
        lost = reader.lost_ticks
        counts = dict(reader.counts)
        unknown = dict(reader.unknown_values)
        span = min(reader.span_ticks, ticks)
        stride = reader.telemetry_stride
    csv_path = trace_path.with_suffix(".csv")
    columns = ["tick", *TELEMETRY_COLUMNS.values()]
    with io.StringIO(newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in columns})
        write_atomically(csv_path, fh.getvalue())
    return {"trace": str(trace_path), "csv": str(csv_path), "ticks": span,
            "ticks_requested": ticks, "samples": len(rows), "telemetry_divider": stride,
            "lost_ticks": lost, "frames": counts, "unknown_values": unknown,
            "complete": span >= ticks and lost == 0, "wall_s": time.monotonic() - start}


def frames_mask(letters: str) -> int:
    """``ABCD`` (any subset, any order, either case) -> the DID TELEMETRY_FRAMES mask."""
    chosen = set(letters.upper())
    if not letters or not chosen <= set(FRAME_LETTERS):
        raise ValueError(f"--frames {letters!r}: telemetry frames are letters of "
                         f"{FRAME_LETTERS}")
    return sum(1 << FRAME_LETTERS.index(c) for c in chosen)


def recording_schedule(client: DriveClient, divider: int | None, mask: int | None
                       ) -> tuple[int, int]:
    """Set the drive's telemetry schedule for a recording (None: keep); returns the schedule
    it had, to restore with the same call."""
    before = (struct.unpack(">H", client.read(Did.TELEMETRY_DIVIDER))[0],
              client.read(Did.TELEMETRY_FRAMES)[0])
    if divider is not None:
        client.write(Did.TELEMETRY_DIVIDER, struct.pack(">H", divider))
    if mask is not None:
        client.write(Did.TELEMETRY_FRAMES, bytes((mask,)))
    return before
