"""``fcpid sim``: the platform emulator and drive node(s) on a bus that hosts reach over
socketcand, an SLCAN pseudo-terminal or a python-can bus."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from host.jsonio import write_json
from workbench.cli.common import (
    add_bus_options,
    add_engine_option,
    node_id,
    out,
    output_file,
    positive_float,
    spinner,
    warn,
)

if TYPE_CHECKING:
    from firmware_sim.netsim import Network
    from firmware_sim.runner import SimRunner


def cmd_sim(args: argparse.Namespace) -> int:
    from firmware_sim.runner import SimRunner

    network = _network(args)
    ports = _ports(args, network)
    if not ports and args.duration is None:
        raise ValueError("nothing to serve: give --serve-socketcand, --serial-pty, a python-can "
                         "bus (-i/-c), or --duration for a standalone run")
    runner = SimRunner(network, ports, realtime=args.realtime)
    _announce(args, network, runner)
    _run(args, network, runner, ports)
    _summarise(args, network, runner, ports)
    return 0


def _network(args: argparse.Namespace) -> Network:
    """The drive node(s) and the platform the options ask for."""
    from firmware_sim.platform.config import load_platform
    from workbench.simulate import build_network, load_provisioning

    platform = load_platform(args.platform)
    if args.allow_lower_security_counter and not args.provision:
        raise ValueError("--allow-lower-security-counter is part of the provisioning: give "
                         "--provision DIR too")
    provisioning = (load_provisioning(args.provision, args.allow_lower_security_counter)
                    if args.provision else None)
    return build_network(platform, args.node or [1], args.image, args.params, args.flash,
                         provisioning, args.rig_links, note=warn, drive=args.drive)


def _rig_links(network: Network) -> tuple[str, ...]:
    from protocol.frames import HOST_BUS

    return tuple(name for name in network.channels if name != HOST_BUS)


def _ports(args: argparse.Namespace, network: Network) -> list[Any]:
    """The ports the options open (socketcand, SLCAN pty, python-can bus), each said."""
    from firmware_sim.socketcand_server import SocketcandServer
    from firmware_sim.transport import PythonCanPort, SlcanPtyPort
    from host.bus import bus_configured, open_bus
    from workbench.simulate import is_loopback, parse_endpoint

    links = _rig_links(network)
    ports: list[Any] = []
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
    return ports


def _announce(args: argparse.Namespace, network: Network, runner: SimRunner) -> None:
    """What runs, how it is paced, and each drive's provisioning."""
    from workbench.simulate import default_drive, describe_provisioning

    nodes = ", ".join(str(n) for n in network.drives)
    if args.realtime:
        pacing = "real time"
    elif runner.wall_clock_paced:
        pacing = "real time (a python-can bus cannot hold the simulation back)"
    else:
        pacing = "virtual time (paced by attached hosts)"
    out.print(f"platform {args.platform or 'reference'}, drive node(s) {nodes} "
              f"({args.drive or default_drive()} drive firmware), {pacing}")
    for n, drive in network.drives.items():
        out.print(f"drive {n}: {describe_provisioning(drive.provisioning)}"
                  + (f" (keys from {args.provision})" if drive.provisioning else ""))


def _run(args: argparse.Namespace, network: Network, runner: SimRunner,
         ports: list[Any]) -> None:
    """Run until ``--duration``, Ctrl-C or SIGTERM, with a progress line; the ports closed
    after, whatever stopped it."""
    import signal

    def stop(*_: object) -> None:
        # Only flags: the handler runs in the main thread between two bytecodes, possibly
        # inside a port's lock, so closing the ports here could wait forever. The flags also
        # free a delivery blocked on a host that stopped reading; the ports close below.
        runner.request_stop()

    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, stop)
    ticks = None if args.duration is None else round(args.duration / (network.period_ns * 1e-9))
    try:
        with spinner() as progress:
            task = progress.add_task("running", total=None)

            def show(stats: Any) -> None:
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


def _summarise(args: argparse.Namespace, network: Network, runner: SimRunner,
               ports: list[Any]) -> None:
    """The run's figures, a warning for each port that lost frames, and ``--json``."""
    from workbench.simulate import run_report

    links = _rig_links(network)
    stats = runner.stats
    report = run_report(network, stats, ports)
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
        if counters.get("stalled_clients") or counters.get("dropped_frames"):
            warn(f"{name}: {counters.get('stalled_clients', 0)} client(s) disconnected for not "
                 f"reading, {counters.get('dropped_frames', 0)} frame(s) dropped for full "
                 "clients")
    if args.json:
        write_json(args.json, report)


def add_parser(verbs: argparse._SubParsersAction) -> None:
    sim = verbs.add_parser("sim", help="run the platform emulator and drive node(s) on a bus")
    sim.add_argument("--platform", help="platform TOML (default: the reference platform)")
    source = sim.add_mutually_exclusive_group()
    source.add_argument("--image", help="controller image for the drive(s)")
    source.add_argument("--params", help="params TOML to build the image from (default Table 1)")
    sim.add_argument("--node", type=node_id, action="append",
                     help="drive node id, repeatable for several axes (default 1)")
    sim.add_argument("--serve-socketcand", metavar="[HOST:]PORT",
                     help="serve the bus over the socketcand protocol (binds 127.0.0.1 unless a "
                          "host is given); the bus is channel can0")
    sim.add_argument("--serial-pty", action="store_true",
                     help="offer the bus as an SLCAN device on a pseudo-terminal (prints its path)")
    sim.add_argument("--realtime", action="store_true",
                     help="pace by the wall clock (default: virtual time, paced by hosts; "
                          "always real time on a python-can bus such as vcan0)")
    sim.add_argument("--duration", type=positive_float, metavar="SECONDS",
                     help="stop after this much simulated time (default: until Ctrl-C)")
    sim.add_argument("--json", metavar="FILE", type=output_file,
                     help="write run statistics as JSON")
    add_engine_option(sim)
    sim.add_argument("--drive", choices=("python", "c"), default=None,
                     help="the drive firmware that runs: python (the reference model, default) "
                          "or c (firmware/src/, the drive's C, built for this machine; needs "
                          "the c extra); $FCPID_DRIVE sets the default")
    sim.add_argument("--rig-links", action=argparse.BooleanOptionalAction, default=None,
                     help="each axis's sensor and actuator frames (the emulated plant's, which a "
                          "real drive keeps to itself) on a link of its own, served over "
                          "socketcand as channels rig1, rig2, ...; default: with more than one "
                          "axis (--no-rig-links puts them on the host bus)")
    sim.add_argument("--flash", metavar="FILE", type=output_file,
                     help="keep the drive's flash in FILE (created with the image if missing); "
                          "a restarted sim boots what was flashed. Several nodes: FILE.nodeN")
    sim.add_argument("--provision", metavar="DIR",
                     help="give the drive(s) DIR/signing.pub (images must be signed by its key) "
                          "and DIR/access.secret (security access). Without: unprovisioned "
                          "drives, which nothing can unlock")
    sim.add_argument("--allow-lower-security-counter", action="store_true",
                     help="provision the drive(s) to accept an image with a lower security "
                          "counter than the one they run (a deliberate downgrade)")
    add_bus_options(sim, node=False)
    sim.set_defaults(func=cmd_sim)
