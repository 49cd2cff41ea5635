"""``fcpid tune``: the speed loop tuned by critical proportioning, over the drive's services
and telemetry (a drive on a bus, or the embedded emulator beside the in-process tuning)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.table import Table

from host.jsonio import write_atomically, write_json
from host.params import REFERENCE_PARAMS, load_params
from host.tuning import DEFAULT_RULE, RULES, TuningResult
from workbench.cli.common import (
    add_bus_options,
    out,
    output_file,
    positive_int,
    seed,
    spinner,
)

FIGURES = (("K_u, N·m·s/rad", "speed_ultimate_gain_nm_s_per_rad", 1.0),
           ("T_u, ms", "speed_ultimate_period_s", 1e3),
           ("G_q bandwidth, Hz", "loop_bandwidth_hz", 1.0),
           ("Kp, N·m·s/rad", "kp", 1.0),
           ("Ki, N·m/rad", "ki", 1.0),
           ("Kd, N·m·s²/rad", "kd", 1.0),
           ("kpos, 1/s", "kpos", 1.0))
"""(row label, key of :func:`host.tune.tuning_figures`, scale to the label's unit)."""


def cmd_tune(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from host.bus import open_bus
    from host.client import DriveClient
    from host.keys import access_secret
    from host.sequence import Rig, detect_rig
    from host.tune import compare, tune_drive

    params = load_params(args.params)
    in_process = None
    with ExitStack() as stack:
        if args.interface:
            bus = open_bus(args)
            stack.callback(bus.shutdown)
            client = stack.enter_context(DriveClient(
                bus, args.node, access_secret=access_secret(args.keys, "fcpid tune"),
                timeout_s=5.0))
            rig = Rig(seed=args.seed) if detect_rig(client) else None
            source = f"drive {args.node} on {bus.channel_info}"
        else:
            from firmware_sim.platform.config import load_platform
            from host.image_builder import build_controller_image
            from workbench.cosim_tuning import ziegler_nichols
            from workbench.embedded import EmbeddedEmulator

            platform = load_platform(args.platform)
            in_process = ziegler_nichols(params, platform, args.rule)  # the same steps: 14
            emulator = stack.enter_context(EmbeddedEmulator(
                platform, {args.node: build_controller_image(params)}))
            client = stack.enter_context(emulator.client(args.node))
            rig = Rig(seed=args.seed)
            source = f"embedded emulator ({args.platform or 'reference platform'})"
        with spinner() as progress:
            task = progress.add_task("critical proportioning")
            result, document = tune_drive(
                client, params, rig, args.rule, write=args.write,
                progress=lambda text: progress.update(task, description=text),
                iterations=args.steps)
    document["source"] = source
    document["rig"] = rig is not None
    if in_process is not None:
        document["difference_from_in_process_pct"] = compare(document, in_process)
    _print_figures(args, source, result, in_process, document)
    written = [_write_params(args, result, source)] if args.output else []
    out.print(f"{document['trials']} trials, {document['sim_time_s']:.1f} s of drive time in "
              f"{document['elapsed_s']:.1f} s"
              + ("; the tuned gains are in the drive (until it resets)" if args.write else "")
              + ("; wrote " + ", ".join(written) if written else ""))
    if args.json:
        write_json(args.json, document)
    return 0


def _print_figures(args: argparse.Namespace, source: str, result: TuningResult,
                   in_process: TuningResult | None, document: dict[str, Any]) -> None:
    """The tuned figures, beside the in-process tuning's on the embedded emulator."""
    from host.tune import tuning_figures

    t = Table(title=f"critical proportioning ({source}, rule {args.rule})")
    for col in ("figure", "tuned over the bus", *(("in process", "difference")
                                                  if in_process else ())):
        t.add_column(col)
    tuned = tuning_figures(result)
    reference = tuning_figures(in_process) if in_process is not None else None
    for label, key, scale in FIGURES:
        row = [label, f"{tuned[key] * scale:.5g}"]
        if reference is not None:
            row += [f"{reference[key] * scale:.5g}",
                    f"{document['difference_from_in_process_pct'][key]:+.1f} %"]
        t.add_row(*row)
    out.print(t)


def _write_params(args: argparse.Namespace, result: TuningResult, source: str) -> str:
    """``-o``: the tuned params with the observer's pair chosen anew for these gains, checked
    to load; returns the file's name."""
    from host.image_builder import quantized_header
    from host.observer_design import with_observer_tuning
    from host.params import params_to_toml

    # the observer's pair was chosen for the gains it came with: choose it for these
    tuned_params, note = with_observer_tuning(result.params,
                                              quantized_header(result.params).scalings)
    out.print(note)
    target = Path(args.output)
    write_atomically(target, params_to_toml(tuned_params, f"Tuned by fcpid tune (critical "
                                            f"proportioning, rule {args.rule}) on {source}."))
    load_params(target)  # ready for fcpid image build and fcpid identify --params
    return str(target)


def add_parser(verbs: argparse._SubParsersAction) -> None:
    tune = verbs.add_parser("tune", help="tune the speed loop by critical proportioning, over "
                            "the drive's services and telemetry")
    tune.add_argument("--params", default=str(REFERENCE_PARAMS),
                      help="params TOML the drive's image was built from: scalings, limits and "
                           "friction (default Table 1 file); the tuned gains replace its own")
    tune.add_argument("--platform", help="platform TOML for the embedded emulator (default: the "
                      "reference platform); ignored with -i")
    tune.add_argument("--rule", default=DEFAULT_RULE, choices=tuple(RULES),
                      help=f"Ziegler-Nichols rule (default {DEFAULT_RULE})")
    tune.add_argument("-o", "--output", metavar="TOML", type=output_file,
                      help="write the params TOML with the tuned gains (for image build, "
                           "identify --params)")
    tune.add_argument("--write", action="store_true",
                      help="leave the tuned gains in the drive (live until it resets); default: "
                           "the drive gets its own coefficients back")
    tune.add_argument("--seed", type=seed, default=1,
                      help="noise seed of the emulator's runs (with its rig: reproducible)")
    tune.add_argument("--steps", type=positive_int, default=14,
                      help="bisection steps of the ultimate-gain search (default 14; each "
                           "halves the bracket's log-range: 6 give about 1 %%)")
    tune.add_argument("--keys", metavar="DIR",
                      help="on a bus: the drive's key directory (every trial writes parameters, "
                           "which needs security access); default $FCPID_KEYS. The embedded "
                           "emulator provisions itself")
    tune.add_argument("--json", metavar="FILE", type=output_file,
                      help="write the result as JSON ('-': stdout)")
    add_bus_options(tune)
    tune.set_defaults(func=cmd_tune)
