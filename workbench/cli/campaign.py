"""``fcpid campaign``: robustness, the experiments over many plants, seeds and controllers, on
a Dask cluster (local worker processes or an existing one)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.table import Table
from rich.text import Text

from host.jsonio import write_json
from workbench.cli.common import EXIT_FAILED, err, out, output_directory, output_file, positive_int


def cmd_campaign(args: argparse.Namespace) -> int:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from workbench.campaigns.report import ROBUSTNESS_HEADER, robustness_rows
    from workbench.campaigns.run import dask_client, local_workers, run_campaign, write_results
    from workbench.campaigns.spec import load_spec

    spec = load_spec(args.spec)
    out_dir = Path(args.out)
    where = (f"the cluster at {args.scheduler}" if args.scheduler else
             local_workers(args.workers))
    total = len(spec.cases)
    recorded = 0
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                  MofNCompleteColumn(), TextColumn("[red]{task.fields[failed]} failed"),
                  TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
                  console=err, transient=True) as progress:
        task = progress.add_task(f"{spec.name}: starting {where}", total=total, failed=0)

        def update(done: int, failed: int, total: int) -> None:
            nonlocal recorded
            recorded = done
            progress.update(task, completed=done, failed=failed,
                            description=f"{spec.name} ({where})")

        try:
            outcome = run_campaign(spec, out_dir,
                                   lambda: dask_client(args.workers, args.scheduler), update,
                                   args.retry_failed)
        except KeyboardInterrupt:
            err.print(f"interrupted: {recorded} of {total} cases are in "
                      f"{out_dir / 'cases.csv'}; the same command runs the rest")
            return EXIT_FAILED
    summary = write_results(spec, outcome, out_dir, where)
    if args.json:
        write_json(args.json, summary)
    table = Table(title=f"{spec.name}: robustness over {summary['plants']} plants × "
                        f"{summary['seeds']} seeds")
    for col in ROBUSTNESS_HEADER:
        table.add_column(col)
    for row in robustness_rows(summary["statistics"], spec.controllers, spec.experiments):
        table.add_row(*row)
    out.print(table)
    failed = (Text(f"{summary['failed']} failed", style="red") if summary["failed"]
              else Text("none failed"))
    out.print(Text.assemble(
        f"{summary['cases']} cases (", failed, f"); this run: {outcome.ran} in "
        f"{outcome.elapsed_s:.1f} s on {where}"
        + (f", {outcome.reused} already recorded" if outcome.reused else "")
        + f"; wrote {out_dir / 'cases.csv'}, {out_dir / 'report.md'}, "
        f"{out_dir / 'report.html'}, {out_dir / 'campaign.json'}"))
    return 0


def add_parser(verbs: argparse._SubParsersAction) -> None:
    campaign = verbs.add_parser("campaign", help="robustness: the experiments over many "
                                "plants, seeds and controllers, on Dask")
    campaign.add_argument("spec", help="campaign spec TOML (docs/campaigns.md; examples in "
                          "docs/campaigns/)")
    campaign.add_argument("--out", default="campaign-out", type=output_directory,
                          help="output directory: cases.csv (streamed as cases finish; a "
                               "rerun runs only the cases it lacks), the report and plots")
    campaign.add_argument("--json", metavar="FILE", type=output_file,
                          help="also write campaign.json here")
    where = campaign.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, metavar="N",
                       help="local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on an existing Dask cluster (e.g. tcp://127.0.0.1:8786); its "
                            "workers need fcpid installed")
    campaign.add_argument("--retry-failed", action="store_true",
                          help="run the recorded failed cases again")
    campaign.set_defaults(func=cmd_campaign)
