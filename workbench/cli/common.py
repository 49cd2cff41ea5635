"""What every ``fcpid`` command shares: the consoles, warnings and errors, the exit codes, the
options several commands take (the CAN bus, the simulated engine), and the one place that turns
a library's exception into ``error: ...`` and an exit code.

Exit codes: 0 success, 1 an operation failed, 2 bad usage or bad input file (keys included),
3 image refused (by the tool, or by the drive after the transfer: unsigned, other key, altered,
lower security counter).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.text import Text

from firmware_sim.engines import ENGINES, engine_module, engine_selected
from host.params import ParamsError
from protocol.frames import NODE_ID_MAX, NODE_ID_MIN, RIG_CONTROL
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


class CommandLineParser(argparse.ArgumentParser):
    """argparse with its usage errors as every other error of the tool: one line, ``error:
    ...``, exit code 2 (argparse prints the usage and ``PROG: error: ...``). Subcommands'
    parsers are of the same class (argparse makes them of their parent's)."""

    def error(self, message: str) -> NoReturn:
        error(f"{self.prog}: {message} (see {self.prog} --help)")
        self.exit(EXIT_USAGE)


# -- option types: checked as the command line is parsed, before any work --------------------
def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def finite_float(text: str) -> float:
    """A finite number (no nan, no inf)."""
    value = _number(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0: durations, periods, limits."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (where 0 means "none", as the option's help says)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """The type of an integer option in ``low..high`` (no upper bound: None)."""
    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bounds = f"{low}..{high}" if high is not None else f">= {low}"
            raise argparse.ArgumentTypeError(f"expected an integer {bounds}, got {text!r}")
        return value
    check.__name__ = f"int {low}..{high if high is not None else ''}"
    return check


positive_int = int_in(1)
positive_int.__name__ = "positive_int"
node_id = int_in(NODE_ID_MIN, NODE_ID_MAX)
node_id.__name__ = "node_id"
seed = int_in(0, RIG_CONTROL.fields[RIG_CONTROL.names.index("seed")].raw_range[1])
"""A noise seed: what the emulator's rig frame carries (16 bits), so no two seeds alias."""
seed.__name__ = "seed"


def _writable_directory(directory: Path) -> str | None:
    """Why files cannot be created in ``directory`` (created first if missing), or None."""
    existing = directory
    while not existing.exists():  # the nearest ancestor that exists is where mkdir starts
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a directory"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def output_file(text: str) -> str:
    """A file the command will write ('-': standard output): refused before any work when it
    is a directory or its directory cannot be created or written."""
    if text == "-":
        return text
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, got ''")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory, not a file")
    problem = _writable_directory(path.absolute().parent)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"cannot write {text}: {problem}")
    return text


def output_directory(text: str) -> str:
    """A directory the command will write into (created if missing): refused before any work
    when it is a file or cannot be created or written."""
    if not text:
        raise argparse.ArgumentTypeError("expected a directory name, got ''")
    path = Path(text).absolute()
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is not a directory")
    problem = _writable_directory(path)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"cannot write into {text}: {problem}")
    return text


def spinner(bar: bool = False) -> Progress:
    """The transient progress line on standard error: a spinner, the task's description,
    (a bar,) the time elapsed."""
    bar_column = (BarColumn(),) if bar else ()
    return Progress(SpinnerColumn(), TextColumn("{task.description}"), *bar_column,
                    TimeElapsedColumn(), console=err, transient=True)


def add_bus_options(parser: argparse.ArgumentParser, node: bool = True) -> None:
    """The python-can command-line options, as python-can's own tools name them (``-i``,
    ``-c``, ``-b``, ``--bus-kwargs``; :func:`host.bus.open_bus` reads them), and
    ``--node``."""
    group = parser.add_argument_group("CAN bus (python-can)")
    group.add_argument("-i", "--interface", help="python-can interface (socketcand, socketcan, "
                       "slcan, virtual, ...); default: python-can configuration")
    group.add_argument("-c", "--channel", help="channel (can0, vcan0, a serial port, ...)")
    group.add_argument("-b", "--bitrate", type=positive_int, help="bitrate in bit/s")
    group.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
                       help="extra python-can bus arguments, e.g. host=127.0.0.1 port=29536")
    if node:
        parser.add_argument("--node", type=node_id, default=1,
                            help="drive node id (default 1)")


def require_bus(args: argparse.Namespace, command: str) -> None:
    """Refuse (ValueError: exit 2) a command that talks to a drive when neither the options
    nor python-can's configuration name a bus: these have no embedded emulator."""
    from host.bus import bus_configured

    if not bus_configured(args):
        raise ValueError(f"{command} needs the drive's bus: give -i/-c (e.g. -i socketcand -c "
                         "can0 --bus-kwargs host=127.0.0.1 port=29536) or configure python-can")


def add_engine_option(parser: argparse.ArgumentParser) -> None:
    """``--engine`` of the commands that simulate a drive (read by :func:`run`)."""
    parser.add_argument("--engine", dest="sim_engine", choices=ENGINES, default=None,
                        help="the simulated drive's tick and plant: c (the C port; the "
                             "default where the c extra is installed), python (the default "
                             "without it) or cortex-m4 (the C port emulated: slow); "
                             "$FCPID_ENGINE sets the default")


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
