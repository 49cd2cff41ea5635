"""The bus tools: ``fcpid monitor`` (a drive's live state), ``fcpid telemetry record`` (a
trace and its decoded CSV) and ``fcpid protocol dbc`` (the cyclic frames for other tools)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from rich.progress import Progress, SpinnerColumn, TextColumn
from rich.table import Table

from host.jsonio import write_atomically, write_json
from workbench.cli.common import (
    EXIT_FAILED,
    add_bus_options,
    err,
    error,
    node_id,
    out,
    output_file,
    positive_float,
    require_bus,
    warn,
)

if TYPE_CHECKING:
    from host.cyclic import CyclicReader


def cmd_protocol_dbc(args: argparse.Namespace) -> int:
    from host.dbc import build_database

    database = build_database(args.node or [1], args.bus)
    text = database.as_dbc_string()
    target = Path(args.output)
    write_atomically(target, text)
    out.print(f"wrote {target} ({len(database.messages)} messages)")
    return 0


def cmd_telemetry_record(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from host.bus import open_bus
    from host.client import DriveClient
    from host.telemetry import frames_mask, record, recording_schedule

    require_bus(args, "fcpid telemetry record")
    mask = frames_mask(args.frames) if args.frames else None
    bus = open_bus(args)
    with ExitStack() as stack:
        stack.callback(bus.shutdown)
        notifier = None
        if args.full_rate or mask is not None:  # the drive's schedule, for this recording
            client = stack.enter_context(DriveClient(bus, args.node))
            notifier = client.notifier
            before = recording_schedule(client, 1 if args.full_rate else None, mask)
            stack.callback(lambda: recording_schedule(client, *before))
        ticks = max(1, round(args.duration / args.period))
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), console=err,
                      transient=True) as progress:
            task = progress.add_task("recording", total=ticks)
            result = record(bus, args.node, ticks, Path(args.output), args.period,
                            progress=lambda n: progress.update(task, completed=n,
                                                               description=f"{n}/{ticks} ticks"),
                            notifier=notifier)
    out.print(f"{result['ticks']} ticks ({result['samples']} samples, every "
              f"{result['telemetry_divider'] or '?'} ticks) to {result['trace']} and "
              f"{result['csv']}; lost samples: {result['lost_ticks']}")
    for name, n in sorted(result["unknown_values"].items()):
        warn(f"{n} frames with a {name} the protocol does not define (recorded as they came)")
    if args.json:
        write_json(args.json, result)
    if not result["complete"]:
        error(f"incomplete recording ({result['ticks']} of {result['ticks_requested']} ticks, "
              f"{result['lost_ticks']} lost)")
        return EXIT_FAILED
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    import can
    from rich.live import Live

    from host.bus import open_bus
    from host.client import BusLink
    from host.cyclic import CyclicReader

    require_bus(args, "fcpid monitor")
    bus = open_bus(args)
    reader = CyclicReader(args.node)
    link = BusLink()
    notifier = can.Notifier(bus, [reader, link], timeout=0.05)
    start = time.monotonic()

    def interrupted(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends the watch as Ctrl-C does: with the report

    previous = signal.signal(signal.SIGTERM, interrupted)
    try:
        with Live(_monitor_table(args.node, reader, start), console=out, refresh_per_second=4,
                  transient=False) as live:
            while args.duration is None or time.monotonic() - start < args.duration:
                time.sleep(0.25)
                live.update(_monitor_table(args.node, reader, start))
                if link.error is not None:  # the bus went away: an error, after the report
                    break
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        notifier.stop()
        bus.shutdown()
    if args.json:
        elapsed = time.monotonic() - start
        with reader.lock:
            write_json(args.json, {"node": args.node, "elapsed_s": elapsed,
                                   "frames": dict(reader.counts),
                                   "lost_ticks": reader.lost_ticks,
                                   "emergencies": reader.emergencies,
                                   "unknown_values": dict(reader.unknown_values),
                                   "heartbeat": reader.last.get("HEARTBEAT"),
                                   "bus_error": link.error})
    link.check()
    return 0


def _monitor_table(node: int, reader: CyclicReader, start: float) -> Table:
    """What ``fcpid monitor`` shows now: the heartbeat's fields, the latest speed and command,
    every frame's rate since ``start``, lost ticks, the last emergencies, values the protocol
    lacks (shown as numbers: one odd frame ends no watch)."""
    from protocol.frames import HEARTBEAT, FaultCode, member_name

    t = Table(title=f"drive node {node}")
    t.add_column("item")
    t.add_column("value")
    elapsed = max(time.monotonic() - start, 1e-9)
    with reader.lock:
        hb = reader.last.get("HEARTBEAT")
        counts = dict(reader.counts)
        lost = reader.lost_ticks
        emcy = list(reader.emergencies)
        last_d = reader.last.get("TELEMETRY_D")
        last_b = reader.last.get("TELEMETRY_B")
        unknown = dict(reader.unknown_values)
    if hb:
        for field in HEARTBEAT.fields:
            if field.values is not None:
                t.add_row(field.name, member_name(field.values, hb[field.name]))
    else:
        t.add_row("state", "no heartbeat yet")
    if last_b:
        t.add_row("measured speed", f"{last_b['measured']:.6f} rad/s")
        t.add_row("command", f"{last_b['command']:.4f} N·m")
    if last_d:
        t.add_row("telemetry tick", str(int(last_d["tick"])))
    for name, n in sorted(counts.items()):
        t.add_row(f"{name} rate", f"{n / elapsed:.0f} /s")
    t.add_row("lost telemetry ticks", str(lost))
    for code, tick in emcy[-3:]:
        name = FaultCode(code).name if code in FaultCode._value2member_map_ else hex(code)
        t.add_row("emergency", f"{name} at tick {tick}")
    for name, n in sorted(unknown.items()):
        t.add_row(f"unknown {name} values", str(n))
    return t

def add_parser(verbs: argparse._SubParsersAction) -> None:
    monitor = verbs.add_parser("monitor", help="live state, rates and faults of a drive")
    add_bus_options(monitor)
    monitor.add_argument("--duration", type=positive_float,
                         help="seconds to watch (default: Ctrl-C)")
    monitor.add_argument("--json", metavar="FILE", type=output_file,
                         help="write the final counts as JSON")
    monitor.set_defaults(func=cmd_monitor)

    telemetry = verbs.add_parser("telemetry", help="record telemetry")
    telemetry_verbs = telemetry.add_subparsers(dest="telemetry_verb", required=True,
                                               metavar="ACTION")
    rec = telemetry_verbs.add_parser("record", help="record a trace and a decoded CSV")
    add_bus_options(rec)
    rec.add_argument("--duration", type=positive_float, required=True,
                     help="seconds of drive time, counted in telemetry ticks")
    rec.add_argument("--period", type=positive_float, default=1e-3,
                     help="control period, s (1e-3)")
    rec.add_argument("--full-rate", action="store_true",
                     help="ask the drive for telemetry every tick while recording (services; "
                          "its schedule is restored after). Default: the drive's schedule, "
                          "every 4th tick")
    rec.add_argument("--frames", metavar="LETTERS",
                     help="telemetry frames to ask for while recording, e.g. ABCD (default: the "
                          "drive's, A and B)")
    rec.add_argument("-o", "--output", required=True, type=output_file,
                     help="trace file (.blf, .asc or .log); the CSV goes beside it")
    rec.add_argument("--json", metavar="FILE", type=output_file,
                     help="write the recording summary as JSON")
    rec.set_defaults(func=cmd_telemetry_record)

    protocol_parser = verbs.add_parser("protocol", help="protocol artefacts")
    protocol_verbs = protocol_parser.add_subparsers(dest="protocol_verb", required=True,
                                                    metavar="ACTION")
    dbc = protocol_verbs.add_parser("dbc", help="export the cyclic frames as a DBC file")
    dbc.add_argument("-o", "--output", required=True, type=output_file,
                     help="DBC file to write")
    dbc.add_argument("--node", type=node_id, action="append", help="node ids (default 1)")
    dbc.add_argument("--bus", choices=("all", "drive", "host", "rig"), default="all",
                     help="which frames: all (default); drive: what a real drive's bus carries; "
                          "host: the emulator's host bus (with its test-rig frames); rig: an "
                          "emulated axis's rig link (SYNC, sensor, actuator)")
    dbc.set_defaults(func=cmd_protocol_dbc)
