"""``fcpid platform check``: the platform emulator characterises its own axis."""

from __future__ import annotations

import argparse

from rich.table import Table

from host.jsonio import write_json
from workbench.cli.common import EXIT_FAILED, out, output_file, spinner


def cmd_platform_check(args: argparse.Namespace) -> int:
    from firmware_sim.platform.config import load_platform
    from workbench.platform_check import RAMP_RATE_NM_S, platform_check

    cfg = load_platform(args.platform)
    with spinner() as progress:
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
    return 0 if c["passed"] else EXIT_FAILED


def add_parser(verbs: argparse._SubParsersAction) -> None:
    platform = verbs.add_parser("platform", help="the platform emulator")
    platform_verbs = platform.add_subparsers(dest="platform_verb", required=True, metavar="ACTION")
    check = platform_verbs.add_parser("check", help="self-characterise the emulated axis")
    check.add_argument("--platform", help="platform TOML (default: the reference platform)")
    check.add_argument("--json", metavar="FILE", type=output_file,
                       help="write the report as JSON ('-': stdout)")
    check.set_defaults(func=cmd_platform_check)
