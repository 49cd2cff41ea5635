"""``fcpid bench``: the performance figures, each beside its target."""

from __future__ import annotations

import argparse
from typing import Any

from rich.table import Table

from host.cli.common import out, spinner
from host.jsonio import write_json
from host.params import REFERENCE_PARAMS


def cmd_bench(args: argparse.Namespace) -> int:
    from host.bench import run_benchmarks
    from host.params import load_params

    params = load_params(args.params)
    with spinner() as progress:
        task = progress.add_task("benchmarks", total=None)
        results = run_benchmarks(
            params, args.ticks, progress=lambda name: progress.update(task, description=name),
            socketcand_seconds=args.socketcand_seconds, demo=not args.skip_demo)
    out.print(_table(results))
    if args.json:
        write_json(args.json, results)
    return 0


def _table(results: dict[str, Any]) -> Table:
    """The figures beside their targets (a row only for what was measured)."""
    t = Table(title=f"fcpid bench (Python {results['python']}, {results['machine']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_column("target", justify="right")
    for name, rate in results["controller_ticks_per_s"].items():
        t.add_row(f"controller tick ({name}), ticks/s", f"{rate:,.0f}",
                  "≥ 100,000" if name == "fcpid" else "")
    c = results.get("c_engine", {})
    python_rate = results["controller_ticks_per_s"]["fcpid"]
    for name, rate in c.get("ticks_per_s_per_call", {}).items():
        t.add_row(f"C tick ({name}), one call from Python per tick, ticks/s", f"{rate:,.0f}", "")
    if "ticks_per_s_replay" in c:
        rate = c["ticks_per_s_replay"]
        t.add_row("C tick (fcpid) replaying a file, many ticks per call, ticks/s "
                  f"(× Python: {rate / python_rate:.0f})", f"{rate:,.0f}", "≥ 20 × Python")
    co = results["cosim"]
    t.add_row(f"plant + controller at 1 kHz ({co['sub_steps']} sub-steps), × real time",
              f"{co['realtime_factor']:.1f}", "≥ 40")
    for engine, figure in c.get("cosim", {}).items():
        t.add_row(f"  the same on the {engine} engine, × real time",
                  f"{figure['realtime_factor']:.1f}", "")
    if "cortex_m4" in c:
        m4 = c["cortex_m4"]
        images = [k for k, v in m4.items() if isinstance(v, dict)]
        t.add_row("Cortex-M4 tick (square wave), instructions max / mean: " + "; ".join(images),
                  "; ".join(f"{m4[k]['max']} / {m4[k]['mean']:.0f}" for k in images), "≤ 3,000")
        t.add_row("Cortex-M4 program: .text / RAM (data + bss + stack), bytes",
                  f"{m4['text_bytes']:,} / {m4['ram_bytes']:,}", "")
    if "unavailable" in c:
        t.add_row("C engine", "not installed", c["unavailable"])
    net = results["network"]
    t.add_row("drive + platform nodes, all frames on the simulated bus, FCPID in closed "
              "loop, × real time", f"{net['realtime_factor']:.1f}", "≥ 25")
    t.add_row("  the same with the drive idle (control law skipped), × real time",
              f"{net['idle_realtime_factor']:.1f}", "")
    for where, fl in results.get("flash", {}).items():
        t.add_row(f"flash {fl['image_bytes']} bytes ({where.replace('_', ' ')}), KB/s",
                  f"{fl['bytes_per_s'] / 1e3:.1f}", "≥ 20" if where == "in_process" else "")
    if "socketcand" in results:
        sc = results["socketcand"]
        t.add_row(f"socketcand telemetry, {sc['seconds']:g} s real time: lost ticks / missed "
                  "deadlines", f"{sc['lost_ticks']} / {sc['missed_deadlines']}", "0")
    if "demo" in results:
        d = results["demo"]
        t.add_row(f"fcpid demo wall time ({d['sim_time_s']:.0f} s simulated), s",
                  f"{d['elapsed_s']:.1f}", "≤ 120")
    return t


def add_parser(verbs: argparse._SubParsersAction) -> None:
    bench = verbs.add_parser("bench", help="measure performance figures")
    bench.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="controller parameters TOML (default: the paper's Table 1)")
    bench.add_argument("--ticks", type=int, default=200_000, help="ticks per measurement")
    bench.add_argument("--socketcand-seconds", type=float, default=5.0,
                       help="real-time socketcand telemetry run (0: skip; 60 for acceptance)")
    bench.add_argument("--json", metavar="FILE", help="write the figures as JSON ('-': stdout)")
    bench.add_argument("--skip-demo", action="store_true",
                       help="leave out the full demo run (about a minute)")
    bench.set_defaults(func=cmd_bench)
