"""What every ``fcpid`` command shares: the consoles, warnings and errors, the exit codes, the
options several commands take (the CAN bus, the simulated engine), and the one place that turns
a library's exception into ``error: ...`` and an exit code.

Exit codes: 0 success, 1 an operation failed, 2 bad usage or bad input file (keys included),
3 image refused (by the tool, or by the drive after the transfer: unsigned, other key, altered,
lower security counter).
"""

from __future__ import annotations

import argparse
import sys

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.text import Text

from firmware_sim.engines import ENGINES, engine_module, engine_selected
from host.params import ParamsError
from protocol.image import FEATURE_PRESETS, ImageError

CONTROLLER_NAMES = tuple(FEATURE_PRESETS)
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_IMAGE_REFUSED = 3

PIPED_WIDTH = 1000
"""Columns of output that goes to a file or a pipe: as wide as its widest table, never cut
(rich would fit it into 80 columns and cut numbers)."""


def _console(stderr: bool = False) -> Console:
    """Human output. Never markup: paths, TOML section names and drive texts are printed as
    they are (``[...]`` in them was eaten or raised rich's MarkupError)."""
    stream = sys.stderr if stderr else sys.stdout
    piped = not stream.isatty()
    return Console(stderr=stderr, markup=False, highlight=False, soft_wrap=stderr or piped,
                   width=PIPED_WIDTH if piped else None)


out = _console()
err = _console(stderr=True)


def tagged(tag: str, style: str, message: str) -> Text:
    """``tag: message`` with the tag styled and the message as it is."""
    return Text.assemble((tag, style), message)


def warn(message: str) -> None:
    err.print(tagged("warning", "yellow", f": {message}"))


def error(message: str) -> None:
    err.print(tagged("error", "red", f": {message}"))


def spinner(bar: bool = False) -> Progress:
    """The transient progress line on standard error: a spinner, the task's description,
    (a bar,) the time elapsed."""
    bar_column = (BarColumn(),) if bar else ()
    return Progress(SpinnerColumn(), TextColumn("{task.description}"), *bar_column,
                    TimeElapsedColumn(), console=err, transient=True)


def add_bus_options(parser: argparse.ArgumentParser, node: bool = True) -> None:
    """The python-can command-line options, as python-can's own tools name them (``-i``,
    ``-c``, ``-b``, ``--bus-kwargs``; :func:`host.client.open_bus` reads them), and
    ``--node``."""
    group = parser.add_argument_group("CAN bus (python-can)")
    group.add_argument("-i", "--interface", help="python-can interface (socketcand, socketcan, "
                       "slcan, virtual, ...); default: python-can configuration")
    group.add_argument("-c", "--channel", help="channel (can0, vcan0, a serial port, ...)")
    group.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s")
    group.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
                       help="extra python-can bus arguments, e.g. host=127.0.0.1 port=29536")
    if node:
        parser.add_argument("--node", type=int, default=1, help="drive node id (default 1)")


def require_bus(args: argparse.Namespace, command: str) -> None:
    """Refuse (ValueError: exit 2) a command that talks to a drive when neither the options
    nor python-can's configuration name a bus: these have no embedded emulator."""
    from host.client import bus_configured

    if not bus_configured(args):
        raise ValueError(f"{command} needs the drive's bus: give -i/-c (e.g. -i socketcand -c "
                         "can0 --bus-kwargs host=127.0.0.1 port=29536) or configure python-can")


def add_engine_option(parser: argparse.ArgumentParser) -> None:
    """``--engine`` of the commands that simulate a drive (read by :func:`run`)."""
    parser.add_argument("--engine", dest="sim_engine", choices=ENGINES, default=None,
                        help="the simulated drive's tick: python (default, or $FCPID_ENGINE), "
                             "c (the C port) or cortex-m4 (the C port emulated: slow)")


def run(args: argparse.Namespace) -> int:
    """Run the command ``args`` name (its ``func``) on the engine ``--engine`` chose; what the
    library raises becomes one ``error: ...`` line and the exit code of its kind."""
    if getattr(args, "json", None) == "-":
        out.file = sys.stderr  # standard output carries the JSON document alone
    try:
        engine = getattr(args, "sim_engine", None)
        if engine not in (None, "python"):
            engine_module(engine)  # a missing extra is said before any work starts
        with engine_selected(engine):
            return int(args.func(args))
    except ImageError as exc:
        err.print(tagged("error", "red", f" image refused ({exc.code}): {exc}"))
        return EXIT_IMAGE_REFUSED
    except (ParamsError, ValueError, OSError) as exc:
        error(str(exc))
        return EXIT_USAGE
    except KeyboardInterrupt:
        err.print("interrupted")
        return EXIT_FAILED
    except RuntimeError as exc:  # a drive refused, timed out, or a test found nothing
        error(str(exc))
        return EXIT_FAILED
    finally:
        out.file = None  # back to standard output (main may run again in this process)
