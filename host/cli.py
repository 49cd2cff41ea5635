"""The ``fcpid`` command line: thin wrappers over the host modules.

Exit codes: 0 success, 1 an operation failed, 2 bad usage or bad input file, 3 image refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from host.params import REFERENCE_PARAMS, ParamsError, load_params
from protocol.image import FeatureFlag, ImageError, parse_image

EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_IMAGE_REFUSED = 3

out = Console()
err = Console(stderr=True, soft_wrap=True)


def write_json(path: str, document: dict[str, Any]) -> None:
    """Write ``document`` as JSON to ``path`` ('-' is standard output), creating parent dirs."""
    text = json.dumps(document, indent=2, sort_keys=False) + "\n"
    if path == "-":
        sys.stdout.write(text)
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(target)


def _read_image(path: str):
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ParamsError(f"{path}: no such file") from None
    except OSError as exc:
        raise ParamsError(f"{path}: cannot read ({exc.strerror})") from None
    return parse_image(data)


def cmd_image_build(args: argparse.Namespace) -> int:
    from host.image_builder import build_controller_image
    from host.inspect import image_report

    params = load_params(args.params)
    if args.controller == "pid":
        params = params.with_features(FeatureFlag.pid_baseline())
    elif args.controller == "fcpid":
        params = params.with_features(FeatureFlag.fcpid())
    image = build_controller_image(params, lut_points=args.lut_points)
    data = image.to_bytes()
    parse_image(data)  # never write an image the drive would refuse
    target = Path(args.output)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(target)
    names = ", ".join(f.name.lower() for f in FeatureFlag if image.flags & f)
    out.print(f"wrote {target} ({len(data)} bytes, CRC-32 0x{image.crc32:08x}, "
              f"features: {names or 'none (PID baseline)'})")
    if args.json:
        report = image_report(parse_image(data))
        report.pop("feedforward")
        write_json(args.json, {"image": str(target), **report})
    return 0


def _print_report(report: dict[str, Any]) -> None:
    t = Table(title="controller image", show_header=False)
    for key in ("format_version", "crc32", "size_bytes", "hardware_id", "axis_id", "period_s",
                "speed_fs_rad_s", "torque_fs_nm", "lut_points"):
        t.add_row(key, str(report[key]))
    t.add_row("features", ", ".join(report["features"]) or "none (PID baseline)")
    t.add_row("f_yh / lambda_j", f"{report['f_yh']} / {report['lambda_j']} s·√(N·m)")
    out.print(t)
    f = Table(title="segment friction model (as designed)")
    for col in ("dir", "f_max N·m", "f_k N·m", "ω_s rad/s", "m_v N·m·s/rad", "t_yh s", "k1 N·m",
                "k2", "k3 1/s"):
        f.add_column(col)
    for label, v in report["friction"].items():
        f.add_row(label, *(f"{v[k]:.6g}" for k in ("f_max", "f_k", "omega_s", "m_v", "t_yh_s",
                                                    "k1", "k2", "k3")))
    out.print(f)
    c = Table(title="controller (dequantised from the image)", show_header=False)
    for k, v in report["controller"].items():
        c.add_row(k, f"{v:.6g}")
    out.print(c)


def cmd_image_inspect(args: argparse.Namespace) -> int:
    from host.inspect import image_report

    image = _read_image(args.image)
    report = image_report(image, t_yh_s=args.t_yh)
    _print_report(report)
    if args.json:
        write_json(args.json, report)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from host.bench import run_benchmarks

    params = load_params(args.params)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=err, transient=True) as progress:
        task = progress.add_task("benchmarks", total=None)
        results = run_benchmarks(
            params, args.ticks, progress=lambda name: progress.update(task, description=name))
    t = Table(title=f"fcpid bench (Python {results['python']}, {results['machine']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_column("target", justify="right")
    for name, rate in results["controller_ticks_per_s"].items():
        t.add_row(f"controller tick ({name}), ticks/s", f"{rate:,.0f}",
                  "≥ 100,000" if name == "fcpid" else "")
    co = results["cosim"]
    t.add_row(f"plant + controller at 1 kHz ({co['sub_steps']} sub-steps), × real time",
              f"{co['realtime_factor']:.1f}", "≥ 40")
    out.print(t)
    if args.json:
        write_json(args.json, results)
    return 0


def cmd_platform_check(args: argparse.Namespace) -> int:
    from firmware_sim.platform.config import load_platform
    from host.platform_check import RAMP_RATE_NM_S, platform_check

    cfg = load_platform(args.platform)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=err, transient=True) as progress:
        task = progress.add_task("platform check", total=None)
        report = platform_check(cfg, progress=lambda s: progress.update(task, description=s))
    t = Table(title=f"platform check ({args.platform or 'reference platform'})")
    for col in ("measurement", "cw", "ccw", "configured cw / ccw"):
        t.add_column(col)
    ss = report["steady_state"]
    t.add_row("steady-state friction, worst error over "
              f"{ss['cw']['speed_rad_s'][0]:.0e}..{ss['cw']['speed_rad_s'][-1]:.2f} rad/s",
              f"{ss['cw']['max_relative_error']:.2e}", f"{ss['ccw']['max_relative_error']:.2e}",
              "Stribeck curve (eq 7)")
    b, bc = report["breakaway_nm"], report["breakaway_configured_nm"]
    t.add_row(f"breakaway under a {RAMP_RATE_NM_S} N·m/s ramp, N·m",
              f"{b['cw']:.4f}", f"{b['ccw']:.4f}",
              f"{bc['cw']:.4f} / {bc['ccw']:.4f}")
    for p in report["presliding"]:
        t.add_row(f"displacement at {p['torque_nm']:.3f} N·m held, µrad",
                  f"{p['displacement_rad'] * 1e6:.1f}", "",
                  f"elastic {p['elastic_estimate_rad'] * 1e6:.1f}")
    ol = report["open_loop_step"]
    t.add_row(f"open-loop {ol['torque_nm']} N·m step, mean accel. rad/s²",
              f"{ol['mean_acceleration_rad_s2']:.2f}", "",
              f"(T-f_k)/J = {ol['coulomb_estimate_rad_s2']:.2f}")
    out.print(t)
    if args.json:
        write_json(args.json, report)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fcpid",
        description="Friction-compensated PID servo toolkit (segment friction model).")
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    image = verbs.add_parser("image", help="build and inspect controller images")
    image_verbs = image.add_subparsers(dest="image_verb", required=True, metavar="ACTION")
    build = image_verbs.add_parser("build", help="build an image from a params TOML")
    build.add_argument("--params", required=True, help="controller parameters TOML")
    build.add_argument("-o", "--output", required=True, help="image file to write")
    build.add_argument("--controller", choices=("asgiven", "fcpid", "pid"), default="asgiven",
                       help="feature preset: the file's [features] (default), every addition "
                            "on (fcpid), or the eq 13 baseline with the same gains (pid)")
    build.add_argument("--lut-points", type=int, default=129,
                       help="entries per look-up table (default 129)")
    build.add_argument("--json", metavar="FILE", help="also write a JSON summary ('-': stdout)")
    build.set_defaults(func=cmd_image_build)

    inspect = image_verbs.add_parser("inspect", help="verify and describe an image")
    inspect.add_argument("image", help="image file")
    inspect.add_argument("--t-yh", type=float, default=None, metavar="SECONDS",
                         help="t_yh at which k3 is stated (default: eq 12 with u_in = f_max)")
    inspect.add_argument("--json", metavar="FILE", help="write the report as JSON ('-': stdout)")
    inspect.set_defaults(func=cmd_image_inspect)

    platform = verbs.add_parser("platform", help="the platform emulator")
    platform_verbs = platform.add_subparsers(dest="platform_verb", required=True, metavar="ACTION")
    check = platform_verbs.add_parser("check", help="self-characterise the emulated axis")
    check.add_argument("--platform", help="platform TOML (default: the reference platform)")
    check.add_argument("--json", metavar="FILE", help="write the report as JSON ('-': stdout)")
    check.set_defaults(func=cmd_platform_check)

    bench = verbs.add_parser("bench", help="measure performance figures")
    bench.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="controller parameters TOML (default: the paper's Table 1)")
    bench.add_argument("--ticks", type=int, default=200_000, help="ticks per measurement")
    bench.add_argument("--json", metavar="FILE", help="write the figures as JSON ('-': stdout)")
    bench.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ImageError as exc:
        err.print(f"[red]error[/red] image refused ({exc.code}): {exc}", highlight=False)
        return EXIT_IMAGE_REFUSED
    except (ParamsError, ValueError) as exc:
        err.print(f"[red]error[/red]: {exc}", highlight=False)
        return EXIT_USAGE
    except KeyboardInterrupt:
        err.print("interrupted")
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
