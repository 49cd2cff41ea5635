"""The ``fcpid`` command line: one module per command group, each only parsing its arguments
and calling the library (as python-can keeps one module per tool).

- :mod:`workbench.cli.common`: consoles, warnings and errors, exit codes, the shared bus and
  engine options, and the error handling every command runs under
  (:func:`workbench.cli.common.run`).
- :mod:`~workbench.cli.image` (build, inspect, replay, sign, read), :mod:`~workbench.cli.keys`,
  :mod:`~workbench.cli.platform`, :mod:`~workbench.cli.tune`, :mod:`~workbench.cli.identify`,
  :mod:`~workbench.cli.experiment` (experiment, demo), :mod:`~workbench.cli.campaign`,
  :mod:`~workbench.cli.sim`, :mod:`~workbench.cli.bustools` (monitor, telemetry record,
  protocol dbc), :mod:`~workbench.cli.flash`, :mod:`~workbench.cli.bench`.

Handlers import what they run inside themselves, so ``fcpid --help`` loads no more than the
parsers need.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from workbench.cli import (
    bench,
    bustools,
    campaign,
    experiment,
    flash,
    identify,
    image,
    keys,
    platform,
    sim,
    tune,
)
from workbench.cli.common import (
    EXIT_FAILED,
    EXIT_IMAGE_REFUSED,
    EXIT_USAGE,
    CommandLineParser,
    run,
)

__all__ = ["EXIT_FAILED", "EXIT_IMAGE_REFUSED", "EXIT_USAGE", "build_parser", "main"]

COMMANDS = (image.add_parser, keys.add_parser, platform.add_parser, tune.add_parser,
            identify.add_parser, experiment.add_experiment_parser, campaign.add_parser,
            experiment.add_demo_parser, sim.add_parser, bustools.add_parser, flash.add_parser,
            bench.add_parser)
"""Each adds its command(s) to ``fcpid``; in this order ``fcpid --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = CommandLineParser(
        prog="fcpid",
        description="Friction-compensated PID servo toolkit (segment friction model).")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in COMMANDS:
        add(verbs)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``fcpid`` with ``argv``; returns the exit code, a usage error's (2) included."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0), or a usage error said in one line (2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_USAGE)
    return run(args)
