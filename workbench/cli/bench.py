"""``fcpid bench``: the performance figures, each beside its target."""

from __future__ import annotations

import argparse
from typing import Any

from rich.table import Table

from host.jsonio import write_json
from host.params import REFERENCE_PARAMS
from workbench.cli.common import non_negative_float, out, output_file, positive_int, spinner


def cmd_bench(args: argparse.Namespace) -> int:
    from host.params import load_params
    from workbench.bench import run_benchmarks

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
    from workbench.bench import benchmark_rows

    t = Table(title=f"fcpid bench (Python {results['python']}, {results['machine']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_column("target", justify="right")
    for row in benchmark_rows(results):
        t.add_row(*row)
    return t


def add_parser(verbs: argparse._SubParsersAction) -> None:
    bench = verbs.add_parser("bench", help="measure performance figures")
    bench.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="controller parameters TOML (default: the paper's Table 1)")
    bench.add_argument("--ticks", type=positive_int, default=200_000,
                       help="ticks per measurement")
    bench.add_argument("--socketcand-seconds", type=non_negative_float, default=5.0,
                       help="real-time socketcand telemetry run (0: skip; 60 for acceptance)")
    bench.add_argument("--json", metavar="FILE", type=output_file,
                       help="write the figures as JSON ('-': stdout)")
    bench.add_argument("--skip-demo", action="store_true",
                       help="leave out the full demo run (about a minute)")
    bench.set_defaults(func=cmd_bench)
