"""``fcpid identify``: the axis friction identified over the drive's services and telemetry
(paper §3.2), written as a params TOML ready for ``fcpid image build``, a report and plots."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.table import Table

from host.jsonio import write_atomically, write_json
from host.params import REFERENCE_PARAMS, load_params
from workbench.cli.common import (
    CONTROLLER_NAMES,
    EXIT_FAILED,
    add_bus_options,
    err,
    out,
    output_directory,
    output_file,
    positive_float,
    positive_int,
    seed,
    spinner,
    warn,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    from firmware_sim.platform.config import PlatformConfig
    from host.client import DriveClient
    from host.identification.options import IdentifyOptions
    from host.identification.result import Identification
    from host.params import ControllerParams

UNIDENTIFIED = ("No params.toml or image was written; the sweep (sweep.csv, "
                "friction_speed.png) shows which points were not steady. Either identify again "
                "with a speed loop stiff enough to slide steadily at those speeds, or give "
                "omega_s from elsewhere with --fallback-omega-s RAD_S[,RAD_S] (cw,ccw): the "
                "measured f_max, f_k and m_v are kept.")


def cmd_identify(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from host.identification.report import write_outputs

    options = _options(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    result, tuned, source = _identify(args, options, load_params(args.params))
    result.report["source"] = source
    result.report["options"] = asdict(options)
    document, written = write_outputs(result, tuned, out_dir)
    _print_result(result, source, written)
    if args.json:
        write_json(args.json, document)
    for warning in result.warnings:
        warn(warning)
    if result.error is not None:
        err.print(f"error: {result.error}. {UNIDENTIFIED}")
        return EXIT_FAILED
    if args.build_image:
        _build_image(args, out_dir)
    return 0


def _options(args: argparse.Namespace) -> IdentifyOptions:
    """The identification's limits from the command line."""
    from host.identification.options import IdentifyOptions, parse_omega_s_pair

    fallback = (parse_omega_s_pair(args.fallback_omega_s) if args.fallback_omega_s is not None
                else None)
    return IdentifyOptions(repeats=args.repeats, max_torque_nm=args.max_torque,
                           max_speed_rad_s=args.max_speed, max_travel_rad=args.max_travel,
                           fallback_omega_s_rad_s=fallback)


def _identify(args: argparse.Namespace, options: IdentifyOptions, base: ControllerParams
              ) -> tuple[Identification, ControllerParams, str]:
    """The commissioning (:func:`host.identification.pipeline.commission`) on the drive the
    bus options name, or on the embedded emulator (its speed loop tuned first unless
    ``--keep-gains``, the platform's truth in the report): (the identification, failed or
    not, the params it ran with, where it ran)."""
    from firmware_sim.platform.config import load_platform
    from host.client import DriveClient
    from workbench.platform_truth import identification_truth

    if args.interface:
        from host.bus import open_bus

        bus = open_bus(args)
        try:
            result, tuned = _commission(base, lambda _tuned: _identify_drive(
                args, options, DriveClient(bus, args.node), emulator=False))
            return result, tuned, f"drive {args.node} on {bus.channel_info}"
        finally:
            bus.shutdown()
    platform = load_platform(args.platform).with_base("none")
    result, tuned = _commission(
        base, lambda params: _identify_embedded(args, options, platform, params),
        None if args.keep_gains else (lambda params: _tune_embedded(params, platform)),
        identification_truth(platform))
    return result, tuned, f"embedded emulator ({args.platform or 'reference platform'})"


def _commission(base: ControllerParams,
                identify: Callable[[ControllerParams], Identification],
                tune: Callable[[ControllerParams], ControllerParams] | None = None,
                truth: dict[str, Any] | None = None) -> tuple[Identification, ControllerParams]:
    """:func:`host.identification.pipeline.commission`'s (identification, the params it ran
    with), a failed one's too: its report is written either way."""
    from host.identification.pipeline import IdentificationError, commission

    try:
        done = commission(base, identify, tune, truth)
    except IdentificationError as exc:
        return exc.result, exc.tuned
    return done.identification, done.tuned


def _tune_embedded(params: ControllerParams, platform: PlatformConfig) -> ControllerParams:
    """The embedded emulator's speed loop tuned by critical proportioning."""
    from workbench.cosim_tuning import ziegler_nichols

    err.print("tuning the embedded emulator's speed loop (critical proportioning)…")
    return ziegler_nichols(params, platform).params


def _identify_embedded(args: argparse.Namespace, options: IdentifyOptions,
                       platform: PlatformConfig, tuned: ControllerParams) -> Identification:
    """The identification on an embedded emulator of ``platform`` running ``tuned``'s PID
    baseline."""
    from host.identification.pipeline import pid_baseline_image
    from workbench.embedded import EmbeddedEmulator

    embedded = EmbeddedEmulator(platform, {args.node: pid_baseline_image(tuned)}).start()
    try:
        return _identify_drive(args, options, embedded.client(args.node), emulator=True)
    finally:
        embedded.stop()


def _identify_drive(args: argparse.Namespace, options: IdentifyOptions, client: DriveClient,
                    emulator: bool) -> Identification:
    """The identification on ``client``'s drive with a progress bar; the emulator's rig
    (seeded ``--seed``) where there is one."""
    from host.identification.identifier import identify
    from host.sequence import Rig, detect_rig

    with client, spinner(bar=True) as progress:
        task = progress.add_task("identification", total=1.0)
        rig = Rig(seed=args.seed) if emulator or detect_rig(client) else None
        return identify(client, options, progress=lambda step, fraction: progress.update(
            task, completed=fraction, description=step), rig=rig)


def _print_result(result: Identification, source: str, written: list[Path]) -> None:
    """The identified friction (beside the truth on an emulator), the axis, and the files."""
    t = Table(title=f"identified friction ({source})")
    for col in ("dir", "f_max N·m", "f_k N·m", "ω_s rad/s", "m_v N·m·s/rad", "ω_s method"):
        t.add_column(col)
    report = result.report
    truth = report.get("truth")
    for d in ("cw", "ccw"):
        r = result.friction(d)
        row = [d] + ["—" if v is None else f"{v:.5g}" for v in (r.f_max, r.f_k, r.omega_s, r.m_v)]
        t.add_row(*row, report["details"][d]["omega_s_method"] or "not identified")
        if truth is not None:
            t.add_row("  truth", *(f"{truth[d][k]:.5g}" for k in ("f_max", "f_k", "omega_s",
                                                                "m_v")), "")
    out.print(t)
    out.print(axis_summary(report))
    out.print(f"λ_J {result.lambda_j:.5g} s·√(N·m), f_yh {result.f_yh}; "
              f"{report['sim_time_s']:.1f} s simulated in {report['elapsed_s']:.1f} s; wrote "
              + ", ".join(str(p) for p in written))


def _build_image(args: argparse.Namespace, out_dir: Path) -> None:
    """``--build-image``: the image of the identified params, with ``--controller``'s flags."""
    from host.image_builder import build_controller_image
    from protocol.image import FEATURE_PRESETS

    params = load_params(out_dir / "params.toml")
    params = params.with_features(FEATURE_PRESETS[args.controller])
    image_bytes = build_controller_image(params).to_bytes()
    write_atomically(Path(args.build_image), image_bytes)
    out.print(f"built {args.build_image} ({len(image_bytes)} bytes)")


def axis_summary(result: dict[str, Any]) -> str:
    """A line on the inertia and the gyro's lag (and their errors against a truth), and the
    observer's process noise, from an identification's report."""
    inertia, gyro = result.get("inertia", {}), result.get("gyro", {})
    errors = result.get("axis_errors") or {}
    parts = []
    if inertia.get("inertia_kg_m2") is not None:
        text = f"inertia {inertia['inertia_kg_m2']:.5g} kg·m²"
        if errors.get("inertia_percent") is not None:
            text += f" ({errors['inertia_percent']:+.2f} %)"
        parts.append(text)
    else:
        parts.append(f"inertia not measured ({inertia.get('error', 'no test')})")
    if gyro.get("bandwidth_hz") is not None:
        delay = gyro["delay_samples"]
        text = (f"gyro {gyro['bandwidth_hz']:.4g} Hz, {delay} sample{'' if delay == 1 else 's'}"
                f" late, residual {gyro['residual_rms_rad'] * 1e6:.2f} µrad")
        if errors.get("gyro_bandwidth_percent") is not None:
            text += (f" ({errors['gyro_bandwidth_percent']:+.2f} %, delay "
                     f"{errors['gyro_delay_samples']:+d})")
        parts.append(text)
    if "observer" in result:
        parts.append(f"observer process noise {result['observer']['process_noise']:g}")
    return "; ".join(parts)


def add_parser(verbs: argparse._SubParsersAction) -> None:
    ident = verbs.add_parser("identify", help="identify the axis friction (paper §3.2)")
    ident.add_argument("--platform", help="platform TOML for the embedded emulator (default: "
                       "the reference platform); ignored with -i")
    ident.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="params TOML for everything but friction (default Table 1 file)")
    ident.add_argument("--keep-gains", action="store_true",
                       help="on the embedded emulator: run the speed loop with --params' gains "
                            "as they are (a file from fcpid tune -o) instead of tuning it "
                            "first; a drive on a bus always runs its own")
    ident.add_argument("--out", default="identify-out", type=output_directory,
                       help="output directory")
    ident.add_argument("--json", metavar="FILE", type=output_file,
                       help="also write the JSON report here")
    ident.add_argument("--build-image", metavar="IMAGE", type=output_file,
                       help="build an image from the identified params too")
    ident.add_argument("--controller", choices=CONTROLLER_NAMES, default="fcpid",
                       help="with --build-image: its preset (default fcpid, the paper's; "
                            "fcpid-presliding uses the identified pre-sliding curve)")
    ident.add_argument("--repeats", type=positive_int, default=3,
                       help="breakaway ramps per direction")
    ident.add_argument("--max-torque", type=positive_float, default=1.0,
                       help="torque limit, N·m")
    ident.add_argument("--max-speed", type=positive_float, default=1.0,
                       help="speed limit, rad/s")
    ident.add_argument("--max-travel", type=positive_float, default=1.0,
                       help="largest excursion of any sweep segment, rad")
    ident.add_argument("--seed", type=seed, default=1,
                       help="noise seed of the emulator's runs (with its rig: reproducible)")
    ident.add_argument("--fallback-omega-s", metavar="RAD_S[,RAD_S]",
                       help="Stribeck speed omega_s (rad/s; one value, or cw,ccw) to use where "
                            "the sweep cannot identify it; the report marks it as given. "
                            "Default: such a run fails with exit code 1")
    add_bus_options(ident)
    ident.set_defaults(func=cmd_identify)
