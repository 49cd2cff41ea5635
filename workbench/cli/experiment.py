"""``fcpid experiment`` (one of the paper's experiments, §5, or its ablation) and ``fcpid
demo`` (tune, identify, build, flash, compare PID with FCPID): on the embedded emulator, or with
``-i`` on a drive over a bus."""

from __future__ import annotations

import argparse
import time
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

from host.jsonio import write_json
from host.params import REFERENCE_PARAMS
from workbench.cli.common import (
    CONTROLLER_NAMES,
    add_bus_options,
    add_engine_option,
    err,
    out,
    output_directory,
    output_file,
    seed,
    spinner,
)

ABLATION_PRESETS = ("fcpid", "fcpid-presliding", "fcpid-observer")
"""The presets ``--ablation`` takes apart (the PID baseline has nothing to remove)."""

if TYPE_CHECKING:
    from workbench.study import DriveLab


def cmd_demo(args: argparse.Namespace) -> int:
    from firmware_sim.engines import default_engine
    from firmware_sim.platform.config import load_platform
    from host.bus import open_bus
    from host.params import load_params
    from host.report import comparison_table
    from workbench.demo import DemoOptions, quick_options, run_demo

    platform = load_platform(args.platform)
    params = load_params(args.params)
    options = quick_options(args.seed) if args.quick else DemoOptions(seed=args.seed)
    options.node = args.node
    out_dir = Path(args.out)
    bus = open_bus(args) if args.interface else None
    try:
        with spinner(bar=True) as progress:
            task = progress.add_task("demo", total=1.0)
            document = run_demo(platform, params, options, out_dir, progress=lambda text, f:
                                progress.update(task, completed=f, description=text), bus=bus,
                                keys=args.keys)
    finally:
        if bus is not None:
            bus.shutdown()
    write_json(str(out_dir / "report.json"), document)
    if args.json:
        write_json(args.json, document)
    out.print(comparison_table(document, args.platform))
    where = "the drive on the bus" if args.interface else (
        f"the embedded emulator, {default_engine()} engine")
    out.print(f"{document['sim_time_s']:.1f} s simulated in {document['elapsed_s']:.1f} s on "
              f"{where} (seed {document['seed']}); wrote {out_dir / 'report.md'}, "
              f"{out_dir / 'report.html'}, {out_dir / 'report.json'} and the plots")
    return 0


def _lab(args: argparse.Namespace, stack: ExitStack) -> DriveLab:
    """The lab ``fcpid experiment`` runs in: on the bus the options name, else the embedded
    emulator."""
    from workbench.inspect import read_image_file
    from workbench.study import lab_on_bus, lab_on_emulator

    image = read_image_file(args.image) if args.image else None
    if args.interface:
        from host.bus import open_bus
        from host.keys import access_secret

        bus = open_bus(args)
        stack.callback(bus.shutdown)
        return lab_on_bus(stack, bus, args.node,
                          access_secret(args.keys, "fcpid experiment on a bus"), image,
                          args.image, args.seed, say=err.print)
    from firmware_sim.platform.config import load_platform

    return lab_on_emulator(stack, load_platform(args.platform), args.node, image, args.params,
                           args.seed, say=err.print)


def cmd_experiment(args: argparse.Namespace) -> int:
    from host.report import study_table, write_plots
    from workbench.study import controller_setup, result_key

    features, oracle = controller_setup(args.controller)
    start = time.monotonic()
    document: dict[str, Any] = {"experiment": args.experiment, "controller": args.controller,
                                "seed": args.seed}
    out_dir = Path(args.out)
    plots: list[Path] = []
    with ExitStack() as stack, spinner() as progress:
        task = progress.add_task(f"{args.experiment} ({args.controller})")
        lab = _lab(args, stack)
        lab.progress = lambda text: progress.update(task, description=text)
        if args.ablation:
            if args.controller not in ABLATION_PRESETS:
                raise ValueError("--ablation removes a preset's additions: use it with "
                                 "--controller " + ", ".join(ABLATION_PRESETS))
            document["ablation"] = lab.ablation(args.experiment, args.controller)
        else:
            figures, trace = lab.run(args.experiment, features, oracle)
            document[args.experiment] = figures
            plots = write_plots({args.experiment: {result_key(args.controller): trace}},
                                out_dir)
        document["sim_time_s"] = lab.sim_time_s
    document["elapsed_s"] = time.monotonic() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(str(out_dir / f"{args.experiment}.json"), document)
    if args.json:
        write_json(args.json, document)
    if "ablation" in document:
        out.print(study_table("ablation", document["ablation"]))
    if args.experiment in document:
        for key, value in document[args.experiment].items():
            if not isinstance(value, dict):
                out.print(f"{key}: {value if not isinstance(value, float) else f'{value:.4g}'}")
    out.print(f"{document['sim_time_s']:.1f} s simulated in {document['elapsed_s']:.1f} s; "
              f"wrote {out_dir / (args.experiment + '.json')}"
              + "".join(f", {p}" for p in plots))
    return 0


def add_experiment_parser(verbs: argparse._SubParsersAction) -> None:
    experiment = verbs.add_parser("experiment", help="one of the paper's experiments (§5)")
    experiment.add_argument("experiment", choices=("square", "ramp", "isolation"),
                            help="square: Exp. 1; ramp: Exp. 2 (lowest smooth speed); "
                                 "isolation: Exp. 3")
    experiment.add_argument("--controller", choices=(*CONTROLLER_NAMES, "oracle"),
                            default="fcpid",
                            help="the image's controller: the paper's FCPID, its PID baseline "
                                 "(eq 13), FCPID with the pre-sliding feed-forward "
                                 "(fcpid-presliding), or the friction observer "
                                 "(fcpid-observer); oracle: the PID baseline plus the "
                                 "plant's own friction of the previous period, the bound for "
                                 "any compensation (the emulator's rig only)")
    experiment.add_argument("--image", help="controller image (embedded: run it; on a bus: "
                            "flash it first). Default: the Table 1 image tuned on the platform")
    experiment.add_argument("--platform", help="platform TOML for the embedded emulator")
    experiment.add_argument("--params", default=str(REFERENCE_PARAMS),
                            help="params TOML for the default image")
    experiment.add_argument("--ablation", action="store_true",
                            help="the --controller preset (fcpid, fcpid-presliding or "
                                 "fcpid-observer) with "
                                 "each addition removed in turn (a table). Friction drift, "
                                 "seeds and plants: fcpid campaign")
    experiment.add_argument("--seed", type=seed, default=1, help="noise seed of the runs")
    experiment.add_argument("--keys", metavar="DIR",
                            help="on a bus: the drive's key directory (switching the controller "
                                 "writes a parameter, which needs security access); default "
                                 "$FCPID_KEYS. The embedded emulator provisions itself")
    experiment.add_argument("--json", metavar="FILE", type=output_file,
                            help="also write the results here")
    experiment.add_argument("--out", default="experiment-out", type=output_directory,
                            help="directory for the JSON and the plots")
    add_engine_option(experiment)
    add_bus_options(experiment)
    experiment.set_defaults(func=cmd_experiment)


def add_demo_parser(verbs: argparse._SubParsersAction) -> None:
    demo = verbs.add_parser("demo", help="tune, identify, build, flash and compare PID with "
                            "FCPID (the paper's §5) on the embedded emulator, or with -i on "
                            "fcpid sim over a bus")
    demo.add_argument("--out", default="demo-out", type=output_directory,
                      help="output directory (report, plots)")
    demo.add_argument("--json", metavar="FILE", type=output_file,
                      help="also write the JSON here")
    demo.add_argument("--seed", type=seed, default=1, help="noise seed (same seed, same JSON)")
    demo.add_argument("--platform", help="platform TOML (default: the reference platform)")
    demo.add_argument("--params", default=str(REFERENCE_PARAMS),
                      help="params TOML for everything identification does not measure")
    demo.add_argument("--quick", action="store_true",
                      help="a shortened run (fewer points, coarse searches), for smoke tests")
    add_engine_option(demo)
    add_bus_options(demo)
    demo.add_argument("--keys", metavar="DIR",
                      help="with -i: the drive's key directory (its access.secret unlocks it, "
                           "its signing.key signs the image flashed); default $FCPID_KEYS. "
                           "The embedded emulator provisions itself with fresh keys")
    demo.set_defaults(func=cmd_demo)
