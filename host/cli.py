"""The ``fcpid`` command line: thin wrappers over the host modules.

Exit codes: 0 success, 1 an operation failed, 2 bad usage or bad input file (keys included),
3 image refused (by the tool, or by the drive after the transfer: unsigned, other key, altered,
lower security counter).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from firmware_sim.engines import ENGINES, engine_module, engine_selected
from host.jsonio import write_json
from host.params import REFERENCE_PARAMS, ParamsError, load_params
from protocol.image import FEATURE_PRESETS, FeatureFlag, ImageError, parse_image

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


def _tagged(tag: str, style: str, message: str) -> Text:
    """``tag: message`` with the tag styled and the message as it is."""
    return Text.assemble((tag, style), message)


def warn(message: str) -> None:
    err.print(_tagged("warning", "yellow", f": {message}"))


def error(message: str) -> None:
    err.print(_tagged("error", "red", f": {message}"))


def _read_image_file(path: str) -> bytes:
    """The bytes of an image file, verified as an image (a signature trailer in form only)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ParamsError(f"{path}: no such file") from None
    except OSError as exc:
        raise ParamsError(f"{path}: cannot read ({exc.strerror})") from None
    parse_image(data)
    return data


def _write_atomically(target: Path, data: bytes) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(target)


def cmd_image_build(args: argparse.Namespace) -> int:
    from host.image_builder import build_controller_image
    from host.inspect import image_report

    params = load_params(args.params)
    if args.controller != "asgiven":
        params = params.with_features(FEATURE_PRESETS[args.controller])
    image = build_controller_image(params, lut_points=args.lut_points)
    data = image.to_bytes()
    parse_image(data)  # never write an image the drive would refuse
    target = Path(args.output)
    _write_atomically(target, data)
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
    t.add_row("signature", f"Ed25519, key {signature['key_fingerprint']}" if signature["signed"]
              else "none (unsigned: a drive refuses it)")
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


def signature_report(data: bytes, public_key_path: str | None = None) -> dict[str, Any]:
    """Whether an image file is signed and by which key; checked against a public key file
    when one is given."""
    from host.keys import load_public_key
    from protocol.image import image_trailer
    from protocol.signing import check_signature, fingerprint, key_hash

    trailer = image_trailer(data)
    signed = trailer is not None and trailer.signature is not None
    report: dict[str, Any] = {
        "signed": signed,
        "key_fingerprint": fingerprint(trailer.key_hash) if signed else None,
        "key_hash": trailer.key_hash.hex() if signed else None,
        "trailer_bytes": trailer.size if trailer is not None else 0,
    }
    if public_key_path is not None:
        public = load_public_key(Path(public_key_path))
        report["check"] = check_signature(data, public).value
        report["checked_with"] = f"{public_key_path} ({fingerprint(key_hash(public))})"
    return report


def cmd_image_inspect(args: argparse.Namespace) -> int:
    from host.inspect import image_report

    data = _read_image_file(args.image)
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
    from protocol.image import MAX_SECURITY_COUNTER
    from protocol.signing import sign_image

    data = _read_image_file(args.image)
    key = load_signing_key(Path(args.key))
    image = parse_image(data)
    if args.security_counter is not None:
        if not 0 <= args.security_counter <= MAX_SECURITY_COUNTER:
            raise ValueError(f"--security-counter {args.security_counter}: must be "
                             f"0..{MAX_SECURITY_COUNTER}")
        image = replace(image, header=replace(image.header,
                                              security_counter=args.security_counter),
                        _encoded=b"")
        data = image.to_bytes()  # a new header and header CRC, the same controller
    signed = sign_image(data, key)
    target = Path(args.output)
    _write_atomically(target, signed)
    signature = signature_report(signed)
    out.print(f"wrote {target} ({len(signed)} bytes, CRC-32 0x{parse_image(signed).crc32:08x}, "
              f"security counter {image.header.security_counter}, signed by key "
              f"{signature['key_fingerprint']})")
    return 0


def cmd_keys_generate(args: argparse.Namespace) -> int:
    from host.keys import KeyMaterial, write_keys

    keys = KeyMaterial.generate()
    paths = write_keys(Path(args.directory), keys)
    out.print(f"wrote {', '.join(str(p) for p in paths.values())} (mode 0600); signing key "
              f"{keys.fingerprint}")
    out.print(f"provision a drive: fcpid sim --provision {args.directory} …; flash it: "
              f"fcpid flash IMAGE --keys {args.directory} … (or FCPID_KEYS={args.directory})")
    return 0


def cmd_image_replay(args: argparse.Namespace) -> int:
    from host.replay import output_text, read_inputs, replay

    image = parse_image(_read_image_file(args.image))
    inputs = read_inputs(Path(args.inputs))
    result = replay(image, inputs, args.engine)
    text = output_text(Path(args.image).name, image, Path(args.inputs).name, result.rows)
    console = err if "-" in (args.output, args.json) else out
    if args.output == "-":
        sys.stdout.write(text)
    elif args.output:
        target = Path(args.output)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(target)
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


def cmd_bench(args: argparse.Namespace) -> int:
    from host.bench import run_benchmarks

    params = load_params(args.params)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=err, transient=True) as progress:
        task = progress.add_task("benchmarks", total=None)
        results = run_benchmarks(
            params, args.ticks, progress=lambda name: progress.update(task, description=name),
            socketcand_seconds=args.socketcand_seconds, demo=not args.skip_demo)
    t = Table(title=f"fcpid bench (Python {results['python']}, {results['machine']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_column("target", justify="right")
    for name, rate in results["controller_ticks_per_s"].items():
        t.add_row(f"controller tick ({name}), ticks/s", f"{rate:,.0f}",
                  "≥ 100,000" if name == "fcpid" else "")
    c = results.get("c_engine", {})
    python_rate = results["controller_ticks_per_s"]["fcpid"]
    for name, rate in c.get("ticks_per_s_per_call", {}).items():
        t.add_row(f"C tick ({name}), one call from Python per tick, ticks/s", f"{rate:,.0f}", "")
    if "ticks_per_s_replay" in c:
        rate = c["ticks_per_s_replay"]
        t.add_row("C tick (fcpid) replaying a file, many ticks per call, ticks/s "
                  f"(× Python: {rate / python_rate:.0f})", f"{rate:,.0f}", "≥ 20 × Python")
    co = results["cosim"]
    t.add_row(f"plant + controller at 1 kHz ({co['sub_steps']} sub-steps), × real time",
              f"{co['realtime_factor']:.1f}", "≥ 40")
    for engine, figure in c.get("cosim", {}).items():
        t.add_row(f"  the same on the {engine} engine, × real time",
                  f"{figure['realtime_factor']:.1f}", "")
    if "cortex_m4" in c:
        m4 = c["cortex_m4"]
        images = [k for k, v in m4.items() if isinstance(v, dict)]
        t.add_row("Cortex-M4 tick (square wave), instructions max / mean: " + "; ".join(images),
                  "; ".join(f"{m4[k]['max']} / {m4[k]['mean']:.0f}" for k in images), "≤ 3,000")
        t.add_row("Cortex-M4 program: .text / RAM (data + bss + stack), bytes",
                  f"{m4['text_bytes']:,} / {m4['ram_bytes']:,}", "")
    if "unavailable" in c:
        t.add_row("C engine", "not installed", c["unavailable"])
    net = results["network"]
    t.add_row("drive + platform nodes, all frames on the simulated bus, FCPID in closed "
              "loop, × real time", f"{net['realtime_factor']:.1f}", "≥ 25")
    t.add_row("  the same with the drive idle (control law skipped), × real time",
              f"{net['idle_realtime_factor']:.1f}", "")
    for where, fl in results.get("flash", {}).items():
        t.add_row(f"flash {fl['image_bytes']} bytes ({where.replace('_', ' ')}), KB/s",
                  f"{fl['bytes_per_s'] / 1e3:.1f}", "≥ 20" if where == "in_process" else "")
    if "socketcand" in results:
        sc = results["socketcand"]
        t.add_row(f"socketcand telemetry, {sc['seconds']:g} s real time: lost ticks / missed "
                  "deadlines", f"{sc['lost_ticks']} / {sc['missed_deadlines']}", "0")
    if "demo" in results:
        d = results["demo"]
        t.add_row(f"fcpid demo wall time ({d['sim_time_s']:.0f} s simulated), s",
                  f"{d['elapsed_s']:.1f}", "≤ 120")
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
    mem = report["memory"]

    def relaxation(d: str) -> str:
        r = mem[d]["relaxation_rad"]
        return "no memory" if r is None else f"{r * 1e3:.3f}"
    t.add_row("friction relaxation after a speed step, mrad of travel", relaxation("cw"),
              relaxation("ccw"), "slip distance " + " / ".join(
                  f"{mem[d]['slip_distance_rad'] * 1e3:g}" for d in ("cw", "ccw")))
    ol = report["open_loop_step"]
    t.add_row(f"open-loop {ol['torque_nm']} N·m step, mean accel. rad/s²",
              f"{ol['mean_acceleration_rad_s2']:.2f}", "",
              f"(T-f_k)/J = {ol['coulomb_estimate_rad_s2']:.2f}")
    out.print(t)
    c = report["checks"]
    for name, label in (("steady_state", "steady state"), ("breakaway", "breakaway"),
                        ("memory", "memory")):
        check = c[name]
        worst = check["worst_relative_error"]
        figure = "not configured" if worst is None else f"worst {worst:.2%}"
        out.print(f"{label}: {'passed' if check['passed'] else 'FAILED'} ({figure}, limit "
                  f"{check['limit']:.1%})")
    if args.json:
        write_json(args.json, report)
    return 0 if c["passed"] else 1


def cmd_sim(args: argparse.Namespace) -> int:
    import signal

    from firmware_sim.platform.config import load_platform
    from firmware_sim.runner import SimRunner
    from firmware_sim.transport import PythonCanPort, SlcanPtyPort, SocketcandServer
    from host.client import bus_configured, open_bus
    from host.simulate import build_network, is_loopback, load_provisioning, parse_endpoint
    from protocol.frames import HOST_BUS

    platform = load_platform(args.platform)
    if args.allow_lower_security_counter and not args.provision:
        raise ValueError("--allow-lower-security-counter is part of the provisioning: give "
                         "--provision DIR too")
    provisioning = (load_provisioning(args.provision, args.allow_lower_security_counter)
                    if args.provision else None)
    network = build_network(platform, args.node or [1], args.image, args.params, args.flash,
                            provisioning, args.rig_links)
    links = tuple(name for name in network.channels if name != HOST_BUS)
    ports = []
    if args.serve_socketcand:
        host, port = parse_endpoint(args.serve_socketcand)
        if not is_loopback(host):
            warn(f"serving on {host}, not loopback: other machines can reach this bus")
        server = SocketcandServer(host, port, channel="can0", more_channels=links)
        ports += [server, *server.channel_ports]
        out.print(f"socketcand on {server.address[0]}:{server.address[1]}, channel can0 "
                  f"(python-can: -i socketcand --bus-kwargs host={server.address[0]} "
                  f"port={server.address[1]} -c can0)")
        if links:
            out.print(f"the axes' sensor and actuator frames (emulator only) on channels "
                      f"{', '.join(links)}")
    elif links:
        out.print("the axes' sensor and actuator frames (emulator only) run on links of their "
                  "own inside the emulator, off the host bus")
    if args.serial_pty:
        pty_port = SlcanPtyPort()
        ports.append(pty_port)
        out.print(f"SLCAN serial device on {pty_port.path} (python-can: -i slcan "
                  f"-c {pty_port.path} -b 1000000)")
    if args.interface or (not ports and bus_configured(args)):
        bus = open_bus(args)
        ports.append(PythonCanPort(bus))
        out.print(f"attached to {ports[-1].name.removeprefix('python-can:')}")
    if not ports and args.duration is None:
        raise ValueError("nothing to serve: give --serve-socketcand, --serial-pty, a python-can "
                         "bus (-i/-c), or --duration for a standalone run")
    runner = SimRunner(network, ports, realtime=args.realtime)
    nodes = ", ".join(str(n) for n in network.drives)
    if args.realtime:
        pacing = "real time"
    elif runner.wall_clock_paced:
        pacing = "real time (a python-can bus cannot hold the simulation back)"
    else:
        pacing = "virtual time (paced by attached hosts)"
    out.print(f"platform {args.platform or 'reference'}, drive node(s) {nodes}, {pacing}")

    def stop(*_: object) -> None:
        # Only flags: the handler runs in the main thread between two bytecodes, possibly
        # inside a port's lock, so closing the ports here could wait forever. The flags also
        # free a delivery blocked on a host that stopped reading; the ports close below.
        runner.request_stop()

    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, stop)
    ticks = None if args.duration is None else round(args.duration / (network.period_ns * 1e-9))
    try:
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                      console=err, transient=True) as progress:
            task = progress.add_task("running", total=None)

            def show(stats) -> None:
                sim_s = stats.ticks * network.period_ns * 1e-9
                progress.update(task, description=f"{stats.ticks} ticks, {sim_s:.1f} s "
                                f"simulated, {stats.missed_deadlines} missed deadlines")
            runner.run(ticks, progress=show)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        for port in ports:
            port.close()
    stats = runner.stats
    report = {"ticks": stats.ticks, "sim_time_s": stats.ticks * network.period_ns * 1e-9,
              "wall_s": stats.wall_s, "paused_s": stats.paused_s,
              "missed_deadlines": stats.missed_deadlines, "inbound_frames": stats.inbound_frames,
              "inbound_rejected": stats.inbound_rejected, "bus_load": network.bus.load,
              "bus_load_peak_period": network.load()[HOST_BUS]["peak_period"],
              "channels": network.load(),
              "drives": {n: {"state": d.state.name, "ticks": d.counters.ticks,
                             "missed_sensor": d.counters.missed_sensor,
                             "faults": d.counters.faults} for n, d in network.drives.items()},
              "ports": {port.name: port.counters for port in ports}}
    links_load = (f"; rig links {max(report['channels'][n]['mean'] for n in links):.0%}"
                  if links else "")
    out.print(f"stopped after {stats.ticks} ticks ({report['sim_time_s']:.2f} s simulated, "
              f"{stats.wall_s:.2f} s wall, host bus load {network.bus.load:.1%}, busiest "
              f"period {report['bus_load_peak_period']:.1%}{links_load})")
    for name, counters in report["ports"].items():
        failed = {k: v for k, v in counters.items() if k.endswith("errors") and v}
        if failed:
            warn(f"{name}: {failed} (last: {counters.get('last_error')}); those frames never "
                 "reached that bus")
    if args.json:
        write_json(args.json, report)
    return 0


def cmd_protocol_dbc(args: argparse.Namespace) -> int:
    from host.dbc import build_database

    database = build_database(args.node or [1], args.bus)
    text = database.as_dbc_string()
    target = Path(args.output)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text, encoding="utf-8")
    out.print(f"wrote {target} ({len(database.messages)} messages)")
    return 0


def _telemetry_mask(letters: str) -> int:
    """``ABCD`` (any subset, any order) -> the TELEMETRY_FRAMES mask."""
    bits = {"A": 1, "B": 2, "C": 4, "D": 8}
    if not letters or any(c not in bits for c in letters.upper()):
        raise ValueError(f"--frames {letters!r}: telemetry frames are letters of ABCD")
    return sum(bits[c] for c in set(letters.upper()))


def cmd_telemetry_record(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from host.client import DriveClient, open_bus
    from host.telemetry import record, recording_schedule

    mask = _telemetry_mask(args.frames) if args.frames else None
    bus = open_bus(args)
    with ExitStack() as stack:
        stack.callback(bus.shutdown)
        notifier = None
        if args.full_rate or mask is not None:  # the drive's schedule, for this recording
            client = stack.enter_context(DriveClient(bus, args.node))
            notifier = client.notifier
            before = recording_schedule(client, 1 if args.full_rate else None, mask)
            stack.callback(lambda: recording_schedule(client, *before))
        ticks = round(args.duration / args.period)
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), console=err,
                      transient=True) as progress:
            task = progress.add_task("recording", total=ticks)
            result = record(bus, args.node, ticks, Path(args.output), args.period,
                            progress=lambda n: progress.update(task, completed=n,
                                                               description=f"{n}/{ticks} ticks"),
                            notifier=notifier)
    out.print(f"{result['ticks']} ticks ({result['samples']} samples, every "
              f"{result['telemetry_divider'] or '?'} ticks) to {result['trace']} and "
              f"{result['csv']}; lost samples: {result['lost_ticks']}")
    if args.json:
        write_json(args.json, result)
    if not result["complete"]:
        error(f"incomplete recording ({result['ticks']} of {result['ticks_requested']} ticks, "
              f"{result['lost_ticks']} lost)")
        return EXIT_FAILED
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal

    import can
    from rich.live import Live

    from host.client import BusLink, CyclicReader, open_bus
    from protocol.frames import DriveState, FaultCode, SequencerState
    from protocol.modes import ControlMode

    bus = open_bus(args)
    reader = CyclicReader(args.node)
    link = BusLink()
    notifier = can.Notifier(bus, [reader, link], timeout=0.05)
    start = time.monotonic()

    def table() -> Table:
        t = Table(title=f"drive node {args.node}")
        t.add_column("item")
        t.add_column("value")
        elapsed = max(time.monotonic() - start, 1e-9)
        with reader.lock:
            hb = reader.last.get("HEARTBEAT")
            counts = dict(reader.counts)
            lost = reader.lost_ticks
            emcy = list(reader.emergencies)
            last_d = reader.last.get("TELEMETRY_D")
            last_b = reader.last.get("TELEMETRY_B")
        if hb:
            t.add_row("state", DriveState(int(hb["state"])).name)
            t.add_row("mode", ControlMode(int(hb["mode"])).name)
            t.add_row("sequencer", SequencerState(int(hb["sequencer"])).name)
        else:
            t.add_row("state", "no heartbeat yet")
        if last_b:
            t.add_row("measured speed", f"{last_b['measured']:.6f} rad/s")
            t.add_row("command", f"{last_b['command']:.4f} N·m")
        if last_d:
            t.add_row("telemetry tick", str(int(last_d["tick"])))
        for name, n in sorted(counts.items()):
            t.add_row(f"{name} rate", f"{n / elapsed:.0f} /s")
        t.add_row("lost telemetry ticks", str(lost))
        for code, tick in emcy[-3:]:
            name = FaultCode(code).name if code in FaultCode._value2member_map_ else hex(code)
            t.add_row("emergency", f"{name} at tick {tick}")
        return t

    def interrupted(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends the watch as Ctrl-C does: with the report

    previous = signal.signal(signal.SIGTERM, interrupted)
    try:
        with Live(table(), console=out, refresh_per_second=4, transient=False) as live:
            while args.duration is None or time.monotonic() - start < args.duration:
                time.sleep(0.25)
                live.update(table())
                if link.error is not None:  # the bus went away: an error, after the report
                    break
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        notifier.stop()
        bus.shutdown()
    if args.json:
        elapsed = time.monotonic() - start
        with reader.lock:
            write_json(args.json, {"node": args.node, "elapsed_s": elapsed,
                                   "frames": dict(reader.counts),
                                   "lost_ticks": reader.lost_ticks,
                                   "emergencies": reader.emergencies,
                                   "heartbeat": reader.last.get("HEARTBEAT"),
                                   "bus_error": link.error})
    link.check()
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from host.client import DriveClient, open_bus
    from host.params import params_to_toml
    from host.sequence import Rig, detect_rig
    from host.tune import compare, tune_drive

    params = load_params(args.params)
    in_process = None
    with ExitStack() as stack:
        if args.interface:
            bus = open_bus(args)
            stack.callback(bus.shutdown)
            client = stack.enter_context(DriveClient(
                bus, args.node, access_secret=_access_secret(args.keys, "fcpid tune"),
                timeout_s=5.0))
            rig = Rig(seed=args.seed) if detect_rig(client) else None
            source = f"drive {args.node} on {bus.channel_info}"
        else:
            from firmware_sim.platform.config import load_platform
            from host.embedded import EmbeddedEmulator
            from host.image_builder import build_controller_image
            from host.tuning import ziegler_nichols

            platform = load_platform(args.platform)
            in_process = ziegler_nichols(params, platform, args.rule)  # the same steps: 14
            emulator = stack.enter_context(EmbeddedEmulator(
                platform, {args.node: build_controller_image(params)}))
            client = stack.enter_context(emulator.client(args.node))
            rig = Rig(seed=args.seed)
            source = f"embedded emulator ({args.platform or 'reference platform'})"
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                      console=err, transient=True) as progress:
            task = progress.add_task("critical proportioning")
            result, document = tune_drive(
                client, params, rig, args.rule, write=args.write,
                progress=lambda text: progress.update(task, description=text),
                iterations=args.steps)
    document["source"] = source
    document["rig"] = rig is not None
    if in_process is not None:
        document["difference_from_in_process_pct"] = compare(document, in_process)
    t = Table(title=f"critical proportioning ({source}, rule {args.rule})")
    for col in ("figure", "tuned over the bus", *(("in process", "difference")
                                                  if in_process else ())):
        t.add_column(col)
    rows = (("K_u, N·m·s/rad", "speed_ultimate_gain_nm_s_per_rad", result.speed.gain, None),
            ("T_u, ms", "speed_ultimate_period_s", result.speed.period_s * 1e3, 1e3),
            ("G_q bandwidth, Hz", "loop_bandwidth_hz", result.loop_bandwidth_hz, None),
            ("Kp, N·m·s/rad", "kp", result.params.kp, None),
            ("Ki, N·m/rad", "ki", result.params.ki, None),
            ("Kd, N·m·s²/rad", "kd", result.params.kd, None),
            ("kpos, 1/s", "kpos", result.params.kpos, None))
    for label, key, value, scale in rows:
        row = [label, f"{value:.5g}"]
        if in_process is not None:
            reference = {"speed_ultimate_gain_nm_s_per_rad": in_process.speed.gain,
                         "speed_ultimate_period_s": in_process.speed.period_s,
                         "loop_bandwidth_hz": in_process.loop_bandwidth_hz}.get(
                key, getattr(in_process.params, key, None))
            row += [f"{reference * (scale or 1):.5g}",
                    f"{document['difference_from_in_process_pct'][key]:+.1f} %"]
        t.add_row(*row)
    out.print(t)
    written = []
    if args.output:
        target = Path(args.output)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(params_to_toml(result.params, f"Tuned by fcpid tune (critical "
                                         f"proportioning, rule {args.rule}) on {source}."),
                          encoding="utf-8")
        load_params(target)  # ready for fcpid image build and fcpid identify --params
        written.append(str(target))
    out.print(f"{document['trials']} trials, {document['sim_time_s']:.1f} s of drive time in "
              f"{document['elapsed_s']:.1f} s"
              + ("; the tuned gains are in the drive (until it resets)" if args.write else "")
              + ("; wrote " + ", ".join(written) if written else ""))
    if args.json:
        write_json(args.json, document)
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from firmware_sim.platform.config import load_platform
    from host.client import DriveClient, open_bus
    from host.embedded import EmbeddedEmulator
    from host.identify import IdentifyOptions, identify, parse_omega_s_pair
    from host.identify_report import (
        identification_truth,
        params_toml,
        public_report,
        write_plots,
        write_sweep_csv,
    )
    from host.image_builder import build_controller_image
    from host.params import params_from_mapping
    from host.sequence import Rig, detect_rig
    from host.tuning import ziegler_nichols
    from protocol.tomlschema import parse_toml_text

    fallback = (parse_omega_s_pair(args.fallback_omega_s) if args.fallback_omega_s is not None
                else None)
    options = IdentifyOptions(repeats=args.repeats, max_torque_nm=args.max_torque,
                              max_speed_rad_s=args.max_speed, max_travel_rad=args.max_travel,
                              fallback_omega_s_rad_s=fallback)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = load_params(args.params)
    embedded = None
    truth = None
    if args.interface:
        bus = open_bus(args)
        source = f"drive {args.node} on {bus.channel_info}"
    else:
        platform = load_platform(args.platform).with_base("none")
        err.print("tuning the embedded emulator's speed loop (critical proportioning)…")
        base = ziegler_nichols(base, platform).params
        image = build_controller_image(base.with_features(FeatureFlag.pid_baseline()))
        embedded = EmbeddedEmulator(platform, {args.node: image}).start()
        bus = embedded.bus
        truth = identification_truth(platform)
        source = f"embedded emulator ({args.platform or 'reference platform'})"
    try:
        client = embedded.client(args.node) if embedded is not None else DriveClient(
            bus, args.node)
        with client, Progress(
                SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                TimeElapsedColumn(), console=err, transient=True) as progress:
            task = progress.add_task("identification", total=1.0)
            rig = Rig(seed=args.seed) if embedded is not None or detect_rig(client) else None
            result = identify(client, options, progress=lambda step, fraction: progress.update(
                task, completed=fraction, description=step), rig=rig)
    finally:
        if embedded is not None:
            embedded.stop()
        else:
            bus.shutdown()
    if truth is not None:
        result["truth"] = truth
    result["source"] = source
    result["options"] = asdict(options)
    written = []
    if "error" not in result:
        toml_text = params_toml(result, base)
        params_path = out_dir / "params.toml"
        params_path.write_text(toml_text, encoding="utf-8")
        params_from_mapping(parse_toml_text(toml_text, str(params_path)))  # ready to build
        written.append(params_path)
    write_sweep_csv(result, out_dir / "sweep.csv")
    plots = write_plots(result, out_dir)
    document = public_report(result)
    write_json(str(out_dir / "report.json"), document)
    written += [out_dir / "report.json", out_dir / "sweep.csv", *plots]
    t = Table(title=f"identified friction ({source})")
    for col in ("dir", "f_max N·m", "f_k N·m", "ω_s rad/s", "m_v N·m·s/rad", "ω_s method"):
        t.add_column(col)
    for d in ("cw", "ccw"):
        r = result[d]
        row = [d] + ["—" if r[k] is None else f"{r[k]:.5g}"
                     for k in ("f_max", "f_k", "omega_s", "m_v")]
        t.add_row(*row, result["details"][d]["omega_s_method"] or "not identified")
        if truth is not None:
            t.add_row("  truth", *(f"{truth[d][k]:.5g}" for k in ("f_max", "f_k", "omega_s",
                                                                "m_v")), "")
    out.print(t)
    out.print(f"λ_J {result['lambda_j']:.5g} s·√(N·m), f_yh {result['f_yh']}; "
              f"{result['sim_time_s']:.1f} s simulated in {result['elapsed_s']:.1f} s; wrote "
              + ", ".join(str(p) for p in written))
    if args.json:
        write_json(args.json, document)
    for warning in result.get("warnings", []):
        warn(warning)
    if "error" in result:
        err.print(f"error: {result['error']}. No params.toml or image was written; the "
                  "sweep (sweep.csv, friction_speed.png) shows which points were not steady. "
                  "Either identify again with a speed loop stiff enough to slide steadily at "
                  "those speeds, or give omega_s from elsewhere with --fallback-omega-s "
                  "RAD_S[,RAD_S] (cw,ccw): the measured f_max, f_k and m_v are kept.")
        return 1
    if args.build_image:
        params = load_params(params_path).with_features(FEATURE_PRESETS[args.controller])
        image_bytes = build_controller_image(params).to_bytes()
        Path(args.build_image).parent.mkdir(parents=True, exist_ok=True)
        Path(args.build_image).write_bytes(image_bytes)
        out.print(f"built {args.build_image} ({len(image_bytes)} bytes)")
    return 0


def cmd_flash(args: argparse.Namespace) -> int:
    from host.client import DriveClient, DriveError, open_bus
    from host.flash import ImageRefused, await_confirmation, check_compatible, flash_image

    data = _read_image_file(args.image)
    if not args.interface:
        raise ValueError("fcpid flash needs the drive's bus: give -i/-c (e.g. -i socketcand "
                         "--bus-kwargs host=127.0.0.1 port=29536 -c can0)")
    secret = None if args.dry_run else _access_secret(args.keys, "fcpid flash")
    bus = open_bus(args)
    try:
        with DriveClient(bus, args.node, access_secret=secret, timeout_s=5.0) as client:
            if args.dry_run:
                result = check_compatible(client, data)
                out.print("compatible" if result["compatible"] else
                          _tagged("not compatible", "red", ": " + "; ".join(result["problems"])))
            else:
                with Progress(TextColumn("{task.description}"), BarColumn(),
                              TextColumn("{task.fields[rate]}"), console=err,
                              transient=True) as progress:
                    task = progress.add_task("flashing", total=len(data), rate="")
                    t0 = time.monotonic()
                    sent_bytes = 0

                    def show(sent: int, total: int) -> None:
                        nonlocal sent_bytes
                        sent_bytes = sent
                        dt = max(time.monotonic() - t0, 1e-6)
                        progress.update(task, completed=sent, rate=f"{sent / dt / 1e3:.1f} KB/s")
                    try:
                        result = flash_image(client, data, progress=show)
                    except ImageRefused as exc:
                        error(str(exc))
                        return EXIT_IMAGE_REFUSED
                    except DriveError as exc:
                        if 0 < sent_bytes < len(data):
                            raise DriveError(f"{exc} (after {sent_bytes} of {len(data)} bytes; "
                                             "the drive keeps its running image)") from None
                        raise
                    if not args.no_wait:
                        progress.update(task, description="waiting for the drive to confirm")
                        result = await_confirmation(client, result)
                _print_flash_result(result)
    finally:
        bus.shutdown()
    if args.json:
        write_json(args.json, result)
    if not result.get("compatible", True):
        return EXIT_IMAGE_REFUSED
    if result.get("state", "confirmed") != "confirmed":
        error(f"the drive did not confirm the new image: {result['state']}")
        return EXIT_FAILED
    return 0


def _print_flash_result(result: dict[str, Any]) -> None:
    state = result.get("state", "trial: not confirmed yet (--no-wait)")
    if state == "confirmed":
        state = f"confirmed after {result['confirm_seconds']:.2f} s"
    running = result.get("running_crc32", result["crc32"])
    out.print(f"flashed {result['bytes']} bytes into slot {result['written_slot']} at "
              f"{result['bytes_per_s'] / 1e3:.1f} KB/s; running {running} from slot "
              f"{result['slot']} ({state})")


def _access_secret(keys_option: str | None, purpose: str) -> bytes:
    """The access secret of the key directory named by ``--keys`` or ``FCPID_KEYS``."""
    from host.keys import ACCESS_SECRET, keys_directory, load_access_secret

    return load_access_secret(keys_directory(keys_option, purpose) / ACCESS_SECRET)


def cmd_image_read(args: argparse.Namespace) -> int:
    from host.client import DriveClient, open_bus
    from protocol import uds

    if not args.interface:
        raise ValueError("fcpid image read needs the drive's bus: give -i/-c")
    bus = open_bus(args)
    try:
        with DriveClient(bus, args.node) as client:
            header = client.image_header()
            identity = client.identity()
            parameters = {name: client.read_parameter(name) for name in uds.PARAMETER_NAMES}
            slot, trial = client.read(uds.Did.BOOT_STATE)
    finally:
        bus.shutdown()
    latencies = client.service_latencies_s
    report = {"format_version": header.format_version, "crc32": identity["image_crc32"],
              "hardware_id": header.hardware_id, "axis_id": header.axis_id,
              "period_s": header.period_ns * 1e-9, "speed_fs_rad_s": header.speed_fs_urad_s * 1e-6,
              "torque_fs_nm": header.torque_fs_unm * 1e-6,
              "security_counter": header.security_counter, "slot": "AB"[slot],
              "trial": bool(trial), "raw": parameters,
              "services": {"requests": len(latencies), "max_ms": 1e3 * max(latencies),
                           "mean_ms": 1e3 * sum(latencies) / len(latencies)}}
    t = Table(title=f"image on drive {args.node}", show_header=False)
    for key in ("format_version", "crc32", "hardware_id", "axis_id", "period_s",
                "security_counter", "slot", "trial"):
        t.add_row(key, str(report[key]))
    t.add_row("service answers", f"{len(latencies)} in {report['services']['mean_ms']:.1f} ms "
              f"mean, {report['services']['max_ms']:.1f} ms at most")
    out.print(t)
    if args.json:
        write_json(args.json, report)
    return 0


def _comparison_table(document: dict[str, Any], platform: str | None) -> Table:
    from host.report import comparison_header, comparison_rows

    table = Table(title=f"the controllers against the paper (emulated "
                        f"{platform or 'reference platform'})")
    for col in comparison_header(document):
        table.add_column(col)
    for row in comparison_rows(document):
        table.add_row(*row)
    return table


def cmd_demo(args: argparse.Namespace) -> int:
    from firmware_sim.platform.config import load_platform
    from host.client import open_bus
    from host.demo import DemoOptions, quick_options, run_demo

    platform = load_platform(args.platform)
    params = load_params(args.params)
    options = quick_options(args.seed) if args.quick else DemoOptions(seed=args.seed)
    options.node = args.node
    out_dir = Path(args.out)
    bus = open_bus(args) if args.interface else None
    try:
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                      TimeElapsedColumn(), console=err, transient=True) as progress:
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
    out.print(_comparison_table(document, args.platform))
    out.print(f"{document['sim_time_s']:.1f} s simulated in {document['elapsed_s']:.1f} s "
              f"(seed {document['seed']}); wrote {out_dir / 'report.md'}, "
              f"{out_dir / 'report.html'}, {out_dir / 'report.json'} and the plots")
    return 0


def _experiment_lab(args: argparse.Namespace, stack: Any) -> Any:
    """A DriveLab on the bus the options name, or on the embedded emulator."""
    from host.client import DriveClient, open_bus
    from host.sequence import Rig, detect_rig
    from host.study import DriveLab

    image_bytes = None
    if args.image:
        path = Path(args.image)
        if not path.exists():
            raise ParamsError(f"{args.image}: no such file")
        image_bytes = path.read_bytes()
        parse_image(image_bytes)
    if args.interface:
        from host.flash import flash_image

        bus = open_bus(args)
        stack.callback(bus.shutdown)
        client = stack.enter_context(DriveClient(
            bus, args.node, access_secret=_access_secret(args.keys, "fcpid experiment on a bus"),
            timeout_s=5.0))
        if image_bytes is not None:
            err.print(f"flashing {args.image}…")
            flash_image(client, image_bytes)
        rig = Rig(seed=args.seed) if detect_rig(client) else None
        if rig is None:
            err.print("no emulator rig on this bus: runs start at once, no true angle")
    else:
        from firmware_sim.platform.config import load_platform
        from host.embedded import EmbeddedEmulator
        from host.image_builder import build_controller_image
        from host.tuning import ziegler_nichols

        platform = load_platform(args.platform)
        if image_bytes is not None:
            image = parse_image(image_bytes)
        else:
            err.print("tuning the embedded emulator's speed loop (critical proportioning)…")
            image = build_controller_image(ziegler_nichols(load_params(args.params),
                                                           platform).params)
        emulator = stack.enter_context(EmbeddedEmulator(platform, {args.node: image}))
        client = stack.enter_context(emulator.client(args.node))
        rig = Rig(seed=args.seed)
    lab = DriveLab(client, rig)
    stack.callback(lab.close)
    return lab


def cmd_experiment(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from host.report import study_table, write_plots
    from host.study import controller_setup

    features, oracle = controller_setup(args.controller)
    start = time.monotonic()
    document: dict[str, Any] = {"experiment": args.experiment, "controller": args.controller,
                                "seed": args.seed}
    out_dir = Path(args.out)
    plots: list[Path] = []
    with ExitStack() as stack, Progress(SpinnerColumn(), TextColumn("{task.description}"),
                                        TimeElapsedColumn(), console=err,
                                        transient=True) as progress:
        task = progress.add_task(f"{args.experiment} ({args.controller})")
        lab = _experiment_lab(args, stack)
        lab.progress = lambda text: progress.update(task, description=text)
        if args.ablation:
            if args.controller not in ("fcpid", "fcpid-presliding"):
                raise ValueError("--ablation removes FCPID's additions: use it with "
                                 "--controller fcpid or fcpid-presliding")
            document["ablation"] = lab.ablation(args.experiment, args.controller)
        else:
            figures, trace = lab.run(args.experiment, features, oracle)
            document[args.experiment] = figures
            plots = write_plots({args.experiment: {args.controller: trace}}, out_dir)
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


def cmd_campaign(args: argparse.Namespace) -> int:
    from rich.progress import MofNCompleteColumn, TimeRemainingColumn

    from host.campaign import (
        dask_client,
        load_spec,
        local_workers,
        run_campaign,
        write_results,
    )
    from host.campaign_report import ROBUSTNESS_HEADER, robustness_rows

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: at least 1, got {args.workers}")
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


def _add_engine_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--engine", dest="sim_engine", choices=ENGINES, default=None,
                        help="the simulated drive's tick: python (default, or $FCPID_ENGINE), "
                             "c (the C port) or cortex-m4 (the C port emulated: slow)")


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
    build.add_argument("--controller", choices=("asgiven", *CONTROLLER_NAMES),
                       default="asgiven",
                       help="feature preset: the file's [features] (default), the paper's "
                            "FCPID (fcpid), the eq 13 baseline with the same gains (pid), or "
                            "the paper's design with the pre-sliding feed-forward in place of "
                            "the static zone (fcpid-presliding)")
    build.add_argument("--lut-points", type=int, default=129,
                       help="entries per look-up table (default 129)")
    build.add_argument("--json", metavar="FILE", help="also write a JSON summary ('-': stdout)")
    build.set_defaults(func=cmd_image_build)

    inspect = image_verbs.add_parser("inspect", help="verify and describe an image")
    inspect.add_argument("image", help="image file")
    inspect.add_argument("--t-yh", type=float, default=None, metavar="SECONDS",
                         help="t_yh at which k3 is stated (default: eq 12 with u_in = f_max)")
    inspect.add_argument("--verify", metavar="PUBLIC_KEY",
                         help="also check the signature against this public key file "
                              "(DIR/signing.pub); exit code 3 unless it verifies")
    inspect.add_argument("--json", metavar="FILE", help="write the report as JSON ('-': stdout)")
    inspect.set_defaults(func=cmd_image_inspect)

    rp = image_verbs.add_parser("replay", help="run an image over a file of tick inputs on "
                                "an engine (Python, the C port, or the C port on a Cortex-M4)")
    rp.add_argument("image", help="image file")
    rp.add_argument("--inputs", required=True, metavar="IN.csv",
                    help="tick inputs: columns tick,gyro_q31,mode,ref,pos_ref[,base_rate_q31] "
                         "(tests/vectors/README.md; a vector file will do)")
    rp.add_argument("--engine", choices=ENGINES, default="python",
                    help="python (the reference), c (the C port on this machine) or cortex-m4 "
                         "(the C port on an emulated Cortex-M4, which also measures its cost)")
    rp.add_argument("-o", "--output", metavar="OUT.csv",
                    help="write every tick in the vector format ('-': stdout)")
    rp.add_argument("--json", metavar="FILE", help="write engine, ticks (and the Cortex-M4's "
                    "costs) as JSON ('-': stdout)")
    rp.set_defaults(func=cmd_image_replay)

    sign = image_verbs.add_parser("sign", help="sign an image (Ed25519 trailer, MCUboot-style)")
    sign.add_argument("image", help="image file (signed or not: an old signature is replaced)")
    sign.add_argument("--key", required=True, metavar="FILE",
                      help="the signing key, DIR/signing.key of fcpid keys generate")
    sign.add_argument("-o", "--output", required=True, help="signed image file to write")
    sign.add_argument("--security-counter", type=int, metavar="N",
                      help="set the header's security counter first (0..65535; default: keep "
                           "the image's). Drives refuse an image below the one they run")
    sign.set_defaults(func=cmd_image_sign)

    keys = verbs.add_parser("keys", help="deployment keys (image signing, security access)")
    keys_verbs = keys.add_subparsers(dest="keys_verb", required=True, metavar="ACTION")
    generate = keys_verbs.add_parser("generate", help="new keys: DIR/signing.key, "
                                     "DIR/signing.pub, DIR/access.secret (mode 0600)")
    generate.add_argument("directory", help="directory to create them in (never overwritten)")
    generate.set_defaults(func=cmd_keys_generate)

    platform = verbs.add_parser("platform", help="the platform emulator")
    platform_verbs = platform.add_subparsers(dest="platform_verb", required=True, metavar="ACTION")
    check = platform_verbs.add_parser("check", help="self-characterise the emulated axis")
    check.add_argument("--platform", help="platform TOML (default: the reference platform)")
    check.add_argument("--json", metavar="FILE", help="write the report as JSON ('-': stdout)")
    check.set_defaults(func=cmd_platform_check)

    from host.client import add_bus_arguments

    tune = verbs.add_parser("tune", help="tune the speed loop by critical proportioning, over "
                            "the drive's services and telemetry")
    tune.add_argument("--params", default=str(REFERENCE_PARAMS),
                      help="params TOML the drive's image was built from: scalings, limits and "
                           "friction (default Table 1 file); the tuned gains replace its own")
    tune.add_argument("--platform", help="platform TOML for the embedded emulator (default: the "
                      "reference platform); ignored with -i")
    from host.tuning import DEFAULT_RULE, RULES

    tune.add_argument("--rule", default=DEFAULT_RULE, choices=tuple(RULES),
                      help=f"Ziegler-Nichols rule (default {DEFAULT_RULE})")
    tune.add_argument("-o", "--output", metavar="TOML",
                      help="write the params TOML with the tuned gains (for image build, "
                           "identify --params)")
    tune.add_argument("--write", action="store_true",
                      help="leave the tuned gains in the drive (live until it resets); default: "
                           "the drive gets its own coefficients back")
    tune.add_argument("--seed", type=int, default=1,
                      help="noise seed of the emulator's runs (with its rig: reproducible)")
    tune.add_argument("--steps", type=int, default=14,
                      help="bisection steps of the ultimate-gain search (default 14; each "
                           "halves the bracket's log-range: 6 give about 1 %%)")
    tune.add_argument("--keys", metavar="DIR",
                      help="on a bus: the drive's key directory (every trial writes parameters, "
                           "which needs security access); default $FCPID_KEYS. The embedded "
                           "emulator provisions itself")
    tune.add_argument("--json", metavar="FILE", help="write the result as JSON ('-': stdout)")
    add_bus_arguments(tune)
    tune.set_defaults(func=cmd_tune)

    ident = verbs.add_parser("identify", help="identify the axis friction (paper §3.2)")
    ident.add_argument("--platform", help="platform TOML for the embedded emulator (default: "
                       "the reference platform); ignored with -i")
    ident.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="params TOML for everything but friction (default Table 1 file)")
    ident.add_argument("--out", default="identify-out", help="output directory")
    ident.add_argument("--json", metavar="FILE", help="also write the JSON report here")
    ident.add_argument("--build-image", metavar="IMAGE",
                       help="build an image from the identified params too")
    ident.add_argument("--controller", choices=CONTROLLER_NAMES, default="fcpid",
                       help="with --build-image: its preset (default fcpid, the paper's; "
                            "fcpid-presliding uses the identified pre-sliding curve)")
    ident.add_argument("--repeats", type=int, default=3, help="breakaway ramps per direction")
    ident.add_argument("--max-torque", type=float, default=1.0, help="torque limit, N·m")
    ident.add_argument("--max-speed", type=float, default=1.0, help="speed limit, rad/s")
    ident.add_argument("--max-travel", type=float, default=1.0,
                       help="largest excursion of any sweep segment, rad")
    ident.add_argument("--seed", type=int, default=1,
                       help="noise seed of the emulator's runs (with its rig: reproducible)")
    ident.add_argument("--fallback-omega-s", metavar="RAD_S[,RAD_S]",
                       help="Stribeck speed omega_s (rad/s; one value, or cw,ccw) to use where "
                            "the sweep cannot identify it; the report marks it as given. "
                            "Default: such a run fails with exit code 1")
    add_bus_arguments(ident)
    ident.set_defaults(func=cmd_identify)

    experiment = verbs.add_parser("experiment", help="one of the paper's experiments (§5)")
    experiment.add_argument("experiment", choices=("square", "ramp", "isolation"),
                            help="square: Exp. 1; ramp: Exp. 2 (lowest smooth speed); "
                                 "isolation: Exp. 3")
    experiment.add_argument("--controller", choices=(*CONTROLLER_NAMES, "oracle"),
                            default="fcpid",
                            help="the image's controller: the paper's FCPID, its PID baseline "
                                 "(eq 13), or FCPID with the pre-sliding feed-forward "
                                 "(fcpid-presliding); oracle: the PID baseline plus the "
                                 "plant's own friction of the previous period, the bound for "
                                 "any compensation (the emulator's rig only)")
    experiment.add_argument("--image", help="controller image (embedded: run it; on a bus: "
                            "flash it first). Default: the Table 1 image tuned on the platform")
    experiment.add_argument("--platform", help="platform TOML for the embedded emulator")
    experiment.add_argument("--params", default=str(REFERENCE_PARAMS),
                            help="params TOML for the default image")
    experiment.add_argument("--ablation", action="store_true",
                            help="the --controller preset (fcpid or fcpid-presliding) with "
                                 "each addition removed in turn (a table). Friction drift, "
                                 "seeds and plants: fcpid campaign")
    experiment.add_argument("--seed", type=int, default=1, help="noise seed of the runs")
    experiment.add_argument("--keys", metavar="DIR",
                            help="on a bus: the drive's key directory (switching the controller "
                                 "writes a parameter, which needs security access); default "
                                 "$FCPID_KEYS. The embedded emulator provisions itself")
    experiment.add_argument("--json", metavar="FILE", help="also write the results here")
    experiment.add_argument("--out", default="experiment-out",
                            help="directory for the JSON and the plots")
    _add_engine_argument(experiment)
    add_bus_arguments(experiment)
    experiment.set_defaults(func=cmd_experiment)

    campaign = verbs.add_parser("campaign", help="robustness: the experiments over many "
                                "plants, seeds and controllers, on Dask")
    campaign.add_argument("spec", help="campaign spec TOML (README \"Campaigns\"; "
                          "docs/campaigns/)")
    campaign.add_argument("--out", default="campaign-out",
                          help="output directory: cases.csv (streamed as cases finish; a "
                               "rerun runs only the cases it lacks), the report and plots")
    campaign.add_argument("--json", metavar="FILE", help="also write campaign.json here")
    where = campaign.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on an existing Dask cluster (e.g. tcp://127.0.0.1:8786); its "
                            "workers need fcpid installed")
    campaign.add_argument("--retry-failed", action="store_true",
                          help="run the recorded failed cases again")
    campaign.set_defaults(func=cmd_campaign)

    demo = verbs.add_parser("demo", help="tune, identify, build, flash and compare PID with "
                            "FCPID (the paper's §5) on the embedded emulator, or with -i on "
                            "fcpid sim over a bus")
    demo.add_argument("--out", default="demo-out", help="output directory (report, plots)")
    demo.add_argument("--json", metavar="FILE", help="also write the JSON here")
    demo.add_argument("--seed", type=int, default=1, help="noise seed (same seed, same JSON)")
    demo.add_argument("--platform", help="platform TOML (default: the reference platform)")
    demo.add_argument("--params", default=str(REFERENCE_PARAMS),
                      help="params TOML for everything identification does not measure")
    demo.add_argument("--quick", action="store_true",
                      help="a shortened run (fewer points, coarse searches), for smoke tests")
    _add_engine_argument(demo)
    add_bus_arguments(demo)
    demo.add_argument("--keys", metavar="DIR",
                      help="with -i: the drive's key directory (its access.secret unlocks it, "
                           "its signing.key signs the image flashed); default $FCPID_KEYS. "
                           "The embedded emulator provisions itself with fresh keys")
    demo.set_defaults(func=cmd_demo)

    sim = verbs.add_parser("sim", help="run the platform emulator and drive node(s) on a bus")
    sim.add_argument("--platform", help="platform TOML (default: the reference platform)")
    source = sim.add_mutually_exclusive_group()
    source.add_argument("--image", help="controller image for the drive(s)")
    source.add_argument("--params", help="params TOML to build the image from (default Table 1)")
    sim.add_argument("--node", type=int, action="append",
                     help="drive node id, repeatable for several axes (default 1)")
    sim.add_argument("--serve-socketcand", metavar="[HOST:]PORT",
                     help="serve the bus over the socketcand protocol (binds 127.0.0.1 unless a "
                          "host is given); the bus is channel can0")
    sim.add_argument("--serial-pty", action="store_true",
                     help="offer the bus as an SLCAN device on a pseudo-terminal (prints its path)")
    sim.add_argument("--realtime", action="store_true",
                     help="pace by the wall clock (default: virtual time, paced by hosts; "
                          "always real time on a python-can bus such as vcan0)")
    sim.add_argument("--duration", type=float, metavar="SECONDS",
                     help="stop after this much simulated time (default: until Ctrl-C)")
    sim.add_argument("--json", metavar="FILE", help="write run statistics as JSON")
    _add_engine_argument(sim)
    sim.add_argument("--rig-links", action=argparse.BooleanOptionalAction, default=None,
                     help="each axis's sensor and actuator frames (the emulated plant's, which a "
                          "real drive keeps to itself) on a link of its own, served over "
                          "socketcand as channels rig1, rig2, ...; default: with more than one "
                          "axis (--no-rig-links puts them on the host bus)")
    sim.add_argument("--flash", metavar="FILE",
                     help="keep the drive's flash in FILE (created with the image if missing); "
                          "a restarted sim boots what was flashed. Several nodes: FILE.nodeN")
    sim.add_argument("--provision", metavar="DIR",
                     help="give the drive(s) DIR/signing.pub (images must be signed by its key) "
                          "and DIR/access.secret (security access). Without: unprovisioned "
                          "drives, which nothing can unlock")
    sim.add_argument("--allow-lower-security-counter", action="store_true",
                     help="provision the drive(s) to accept an image with a lower security "
                          "counter than the one they run (a deliberate downgrade)")
    add_bus_arguments(sim, node=False)
    sim.set_defaults(func=cmd_sim)

    monitor = verbs.add_parser("monitor", help="live state, rates and faults of a drive")
    add_bus_arguments(monitor)
    monitor.add_argument("--duration", type=float, help="seconds to watch (default: Ctrl-C)")
    monitor.add_argument("--json", metavar="FILE", help="write the final counts as JSON")
    monitor.set_defaults(func=cmd_monitor)

    telemetry = verbs.add_parser("telemetry", help="record telemetry")
    telemetry_verbs = telemetry.add_subparsers(dest="telemetry_verb", required=True,
                                               metavar="ACTION")
    rec = telemetry_verbs.add_parser("record", help="record a trace and a decoded CSV")
    add_bus_arguments(rec)
    rec.add_argument("--duration", type=float, required=True,
                     help="seconds of drive time, counted in telemetry ticks")
    rec.add_argument("--period", type=float, default=1e-3, help="control period, s (1e-3)")
    rec.add_argument("--full-rate", action="store_true",
                     help="ask the drive for telemetry every tick while recording (services; "
                          "its schedule is restored after). Default: the drive's schedule, "
                          "every 4th tick")
    rec.add_argument("--frames", metavar="LETTERS",
                     help="telemetry frames to ask for while recording, e.g. ABCD (default: the "
                          "drive's, A and B)")
    rec.add_argument("-o", "--output", required=True,
                     help="trace file (.blf, .asc or .log); the CSV goes beside it")
    rec.add_argument("--json", metavar="FILE", help="write the recording summary as JSON")
    rec.set_defaults(func=cmd_telemetry_record)

    protocol_parser = verbs.add_parser("protocol", help="protocol artefacts")
    protocol_verbs = protocol_parser.add_subparsers(dest="protocol_verb", required=True,
                                                    metavar="ACTION")
    dbc = protocol_verbs.add_parser("dbc", help="export the cyclic frames as a DBC file")
    dbc.add_argument("-o", "--output", required=True, help="DBC file to write")
    dbc.add_argument("--node", type=int, action="append", help="node ids (default 1)")
    dbc.add_argument("--bus", choices=("all", "drive", "host", "rig"), default="all",
                     help="which frames: all (default); drive: what a real drive's bus carries; "
                          "host: the emulator's host bus (with its test-rig frames); rig: an "
                          "emulated axis's rig link (SYNC, sensor, actuator)")
    dbc.set_defaults(func=cmd_protocol_dbc)

    from host.client import add_bus_arguments as _bus_args

    fl = verbs.add_parser("flash", help="deploy an image to a drive (verified, A/B, trial boot)")
    fl.add_argument("image", help="controller image file")
    fl.add_argument("--dry-run", action="store_true", help="only check compatibility")
    fl.add_argument("--keys", metavar="DIR",
                    help="the drive's key directory (its access.secret unlocks it); default "
                         "$FCPID_KEYS. The image itself must be signed (fcpid image sign)")
    fl.add_argument("--no-wait", action="store_true",
                    help="return once the drive runs the new image on trial (default: wait "
                         "until it has confirmed it, or rolled back, and exit 0 only when "
                         "confirmed)")
    fl.add_argument("--json", metavar="FILE", help="write the result as JSON")
    _bus_args(fl)
    fl.set_defaults(func=cmd_flash)

    read = image_verbs.add_parser("read", help="read the running image from a drive")
    read.add_argument("--json", metavar="FILE", help="write the report as JSON")
    _bus_args(read)
    read.set_defaults(func=cmd_image_read)

    bench = verbs.add_parser("bench", help="measure performance figures")
    bench.add_argument("--params", default=str(REFERENCE_PARAMS),
                       help="controller parameters TOML (default: the paper's Table 1)")
    bench.add_argument("--ticks", type=int, default=200_000, help="ticks per measurement")
    bench.add_argument("--socketcand-seconds", type=float, default=5.0,
                       help="real-time socketcand telemetry run (0: skip; 60 for acceptance)")
    bench.add_argument("--json", metavar="FILE", help="write the figures as JSON ('-': stdout)")
    bench.add_argument("--skip-demo", action="store_true",
                       help="leave out the full demo run (about a minute)")
    bench.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "json", None) == "-":
        out.file = sys.stderr  # standard output carries the JSON document alone
    try:
        engine = getattr(args, "sim_engine", None)
        if engine not in (None, "python"):
            engine_module(engine)  # a missing extra is said before any work starts
        with engine_selected(engine):
            return int(args.func(args))
    except ImageError as exc:
        err.print(_tagged("error", "red", f" image refused ({exc.code}): {exc}"))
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


if __name__ == "__main__":
    sys.exit(main())
