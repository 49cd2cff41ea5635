"""``fcpid image build|inspect|replay|sign|read``: controller images, on file and on a drive."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rich.table import Table

from firmware_sim.engines import ENGINES
from host.jsonio import write_atomically, write_json
from protocol.image import MAX_LUT_POINTS, MAX_SECURITY_COUNTER
from workbench.cli.common import (
    CONTROLLER_NAMES,
    EXIT_IMAGE_REFUSED,
    add_bus_options,
    err,
    error,
    int_in,
    out,
    output_file,
    positive_float,
    require_bus,
)


def cmd_image_build(args: argparse.Namespace) -> int:
    from host.image_builder import build_controller_image
    from host.params import ParamsError, load_params
    from protocol.image import FEATURE_PRESETS, FeatureFlag, parse_image
    from protocol.scaling import ScalingError
    from workbench.inspect import image_report

    params = load_params(args.params)
    if args.controller != "asgiven":
        params = params.with_features(FEATURE_PRESETS[args.controller])
    try:
        image = build_controller_image(params, lut_points=args.lut_points)
    except (ParamsError, ScalingError) as exc:  # it names the key: say which file holds it
        raise ParamsError(f"{args.params}: {exc}") from None
    data = image.to_bytes()
    parse_image(data)  # never write an image the drive would refuse
    target = Path(args.output)
    write_atomically(target, data)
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
                "speed_fs_rad_s", "torque_fs_nm", "lut_points", "security_counter"):
        t.add_row(key, str(report[key]))
    signature = report["signature"]
    if not signature["signed"]:
        shown = "none (unsigned: a drive refuses it)"
    elif signature["defect"] is not None:
        shown = (f"Ed25519, key {signature['key_fingerprint']}: damaged, {signature['defect']} "
                 "(valid under no key: every drive refuses it)")
    elif "check" not in signature:
        shown = (f"Ed25519, key {signature['key_fingerprint']}: not verified (its form is "
                 "sound; --verify DIR/signing.pub checks it)")
    else:
        shown = f"Ed25519, key {signature['key_fingerprint']}"
    t.add_row("signature", shown)
    if "check" in signature:
        t.add_row("signature check", f"{signature['check']} against {signature['checked_with']}")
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
    o = report["observer"]
    if o["states"]:
        names = ", ".join(f"{k} {v:.6g}" for k, v in o["design"].items())
        table = Table(title=f"friction observer: {o['states']} states, the gyro reads state "
                      f"{o['measured_state']}, the estimate is state {o['disturbance_state']} "
                      f"(clamped to ±{o['bound_nm']:.4g} N·m), its loop's kd "
                      f"{o['kd']:.4g} N·m·s²/rad ({o['kd_share']:.4g} of the PID's); "
                      f"designed for {names}")
        for col in ("state", *(f"phi·x{j}" for j in range(o["states"])), "gamma prev",
                    "gamma new", "gain"):
            table.add_column(col)
        for i in range(o["states"]):
            table.add_row(str(i), *(f"{v:.6g}" for v in o["phi"][i]),
                          f"{o['gamma_prev'][i]:.6g}", f"{o['gamma_new'][i]:.6g}",
                          f"{o['gain'][i]:.6g}")
        out.print(table)


def cmd_image_inspect(args: argparse.Namespace) -> int:
    from protocol.image import parse_image
    from workbench.inspect import image_report, read_image_file, signature_report

    data = read_image_file(args.image)
    report = image_report(parse_image(data), t_yh_s=args.t_yh)
    report["signature"] = signature_report(data, args.verify)
    _print_report(report)
    if args.json:
        write_json(args.json, report)
    if args.verify and report["signature"]["check"] != "valid":
        error(f"signature {report['signature']['check']}: a drive provisioned with "
              f"{args.verify} refuses this image")
        return EXIT_IMAGE_REFUSED
    return 0


def cmd_image_sign(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from host.keys import load_signing_key
    from protocol.image import parse_image
    from protocol.signing import sign_image
    from workbench.inspect import read_image_file, signature_report

    data = read_image_file(args.image)
    key = load_signing_key(Path(args.key))
    image = parse_image(data)
    if args.security_counter is not None:
        image = replace(image, header=replace(image.header,
                                              security_counter=args.security_counter),
                        _encoded=b"")
        data = image.to_bytes()  # a new header and header CRC, the same controller
    signed = sign_image(data, key)
    target = Path(args.output)
    write_atomically(target, signed)
    signature = signature_report(signed)
    out.print(f"wrote {target} ({len(signed)} bytes, CRC-32 0x{parse_image(signed).crc32:08x}, "
              f"security counter {image.header.security_counter}, signed by key "
              f"{signature['key_fingerprint']})")
    return 0


def cmd_image_replay(args: argparse.Namespace) -> int:
    from protocol.image import parse_image
    from workbench.inspect import read_image_file
    from workbench.replay import output_text, read_inputs, replay

    image = parse_image(read_image_file(args.image))
    inputs = read_inputs(Path(args.inputs))
    result = replay(image, inputs, args.engine)
    text = output_text(Path(args.image).name, image, Path(args.inputs).name, result.rows)
    console = err if "-" in (args.output, args.json) else out
    if args.output == "-":
        sys.stdout.write(text)
    elif args.output:
        write_atomically(Path(args.output), text)
    summary: dict[str, Any] = {"engine": result.engine, "ticks": len(result.rows),
                               "image": args.image, "inputs": args.inputs,
                               "output": args.output, **result.measurements}
    console.print(f"replayed {len(result.rows)} ticks of {args.inputs} on the {result.engine} "
                  "engine" + (f"; wrote {args.output}" if args.output not in (None, "-") else ""))
    if "instructions_per_tick" in summary:
        ipt = summary["instructions_per_tick"]
        console.print(f"Cortex-M4: {ipt['max']} instructions per tick at most, {ipt['mean']:.1f} "
                      f"on average; .text {summary['text_bytes']} bytes, RAM "
                      f"{summary['ram_bytes']} bytes (data {summary['data_bytes']} + bss "
                      f"{summary['bss_bytes']} + stack {summary['stack_bytes']})")
    if args.json:
        write_json(args.json, summary)
    return 0


def cmd_image_read(args: argparse.Namespace) -> int:
    from host.bus import open_bus
    from host.client import DriveClient
    from host.flash import running_image_report

    require_bus(args, "fcpid image read")
    bus = open_bus(args)
    try:
        with DriveClient(bus, args.node) as client:
            report = running_image_report(client)
    finally:
        bus.shutdown()
    services = report["services"]
    t = Table(title=f"image on drive {args.node}", show_header=False)
    for key in ("format_version", "crc32", "hardware_id", "axis_id", "period_s",
                "security_counter", "slot", "trial"):
        t.add_row(key, str(report[key]))
    t.add_row("service answers", f"{services['requests']} in {services['mean_ms']:.1f} ms "
              f"mean, {services['max_ms']:.1f} ms at most")
    out.print(t)
    if args.json:
        write_json(args.json, report)
    return 0


def add_parser(verbs: argparse._SubParsersAction) -> None:
    image = verbs.add_parser("image", help="build and inspect controller images")
    image_verbs = image.add_subparsers(dest="image_verb", required=True, metavar="ACTION")
    _add_build(image_verbs)
    _add_inspect(image_verbs)
    _add_replay(image_verbs)
    _add_sign(image_verbs)
    _add_read(image_verbs)


def _add_build(image_verbs: argparse._SubParsersAction) -> None:
    build = image_verbs.add_parser("build", help="build an image from a params TOML")
    build.add_argument("--params", required=True, help="controller parameters TOML")
    build.add_argument("-o", "--output", required=True, type=output_file,
                       help="image file to write")
    build.add_argument("--controller", choices=("asgiven", *CONTROLLER_NAMES),
                       default="asgiven",
                       help="feature preset: the file's [features] (default), the paper's "
                            "FCPID (fcpid), the eq 13 baseline with the same gains (pid), or "
                            "the paper's design with the pre-sliding feed-forward in place of "
                            "the static zone (fcpid-presliding)")
    build.add_argument("--lut-points", type=int_in(2, MAX_LUT_POINTS), default=129,
                       help="entries per look-up table (default 129)")
    build.add_argument("--json", metavar="FILE", type=output_file,
                       help="also write a JSON summary ('-': stdout)")
    build.set_defaults(func=cmd_image_build)


def _add_inspect(image_verbs: argparse._SubParsersAction) -> None:
    inspect = image_verbs.add_parser("inspect", help="verify and describe an image")
    inspect.add_argument("image", help="image file")
    inspect.add_argument("--t-yh", type=positive_float, default=None, metavar="SECONDS",
                         help="t_yh at which k3 is stated (default: eq 12 with u_in = f_max)")
    inspect.add_argument("--verify", metavar="PUBLIC_KEY",
                         help="also check the signature against this public key file "
                              "(DIR/signing.pub); exit code 3 unless it verifies")
    inspect.add_argument("--json", metavar="FILE", type=output_file,
                         help="write the report as JSON ('-': stdout)")
    inspect.set_defaults(func=cmd_image_inspect)


def _add_replay(image_verbs: argparse._SubParsersAction) -> None:
    rp = image_verbs.add_parser("replay", help="run an image over a file of tick inputs on "
                                "an engine (Python, the C port, or the C port on a Cortex-M4)")
    rp.add_argument("image", help="image file")
    rp.add_argument("--inputs", required=True, metavar="IN.csv",
                    help="tick inputs: columns tick,gyro_q31,mode,ref,pos_ref[,base_rate_q31] "
                         "(tests/vectors/README.md; a vector file will do)")
    rp.add_argument("--engine", choices=ENGINES, default="python",
                    help="python (the reference), c (the C port on this machine) or cortex-m4 "
                         "(the C port on an emulated Cortex-M4, which also measures its cost)")
    rp.add_argument("-o", "--output", metavar="OUT.csv", type=output_file,
                    help="write every tick in the vector format ('-': stdout)")
    rp.add_argument("--json", metavar="FILE", type=output_file,
                    help="write engine, ticks (and the Cortex-M4's "
                    "costs) as JSON ('-': stdout)")
    rp.set_defaults(func=cmd_image_replay)


def _add_sign(image_verbs: argparse._SubParsersAction) -> None:
    sign = image_verbs.add_parser("sign", help="sign an image (Ed25519 trailer, MCUboot-style)")
    sign.add_argument("image", help="image file (signed or not: an old signature is replaced)")
    sign.add_argument("--key", required=True, metavar="FILE",
                      help="the signing key, DIR/signing.key of fcpid keys generate")
    sign.add_argument("-o", "--output", required=True, type=output_file,
                      help="signed image file to write")
    sign.add_argument("--security-counter", type=int_in(0, MAX_SECURITY_COUNTER), metavar="N",
                      help="set the header's security counter first (0..65535; default: keep "
                           "the image's). Drives refuse an image below the one they run")
    sign.set_defaults(func=cmd_image_sign)


def _add_read(image_verbs: argparse._SubParsersAction) -> None:
    read = image_verbs.add_parser("read", help="read the running image from a drive")
    read.add_argument("--json", metavar="FILE", type=output_file,
                      help="write the report as JSON")
    add_bus_options(read)
    read.set_defaults(func=cmd_image_read)
