"""Generate the frame, identifier, DID and bus-load tables of protocol/SPEC.md from the
definitions in ``protocol`` (one definition per fact).

    python tools/spec_tables.py       # rewrite the generated section of protocol/SPEC.md
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol import frames as fr  # noqa: E402
from protocol import uds  # noqa: E402
from protocol.canbits import worst_case_frame_bits  # noqa: E402

SPEC = ROOT / "protocol" / "SPEC.md"
BITRATE = 1_000_000
RATE_HZ = 1000


def frame_tables() -> str:
    out = ["| frame | identifier | bytes | sender | period | meaning |",
           "|---|---|---|---|---|---|"]
    for spec in fr.CYCLIC_FRAMES:
        ident = "0x080" if spec.function is None else f"0x{int(spec.function):03X} + node"
        out.append(f"| {spec.name} | {ident} | {spec.length} | {spec.sender} | {spec.period} "
                   f"| {spec.doc} |")
    for spec in fr.CYCLIC_FRAMES:
        out += ["", f"**{spec.name}** (little-endian)", "",
                "| byte | field | type | scale | unit | meaning |", "|---|---|---|---|---|---|"]
        offset = 0
        for f in spec.fields:
            kind = f"{'int' if f.signed else 'uint'}{f.bits}"
            out.append(f"| {offset} | `{f.name}` | {kind} | {f.scale:g} | {f.unit or '—'} | "
                       f"{f.doc} |")
            offset += f.bits // 8
    return "\n".join(out)


def bus_load_table() -> str:
    per_period = [(fr.SYNC, 1), (fr.SENSOR, 1), (fr.ACTUATOR, 1), *((t, 1) for t in
                                                                  fr.TELEMETRY_FRAMES)]
    out = ["| frame (per axis, every period) | worst-case bits incl. stuffing and intermission |",
           "|---|---|"]
    total = 0
    for spec, n in per_period:
        bits = worst_case_frame_bits(spec.length) * n
        total += bits
        out.append(f"| {spec.name} | {bits} |")
    heartbeat = worst_case_frame_bits(fr.HEARTBEAT.length) / 100
    total_axis = total - worst_case_frame_bits(fr.SYNC.length)
    out.append(f"| HEARTBEAT (every 100 periods) | {heartbeat:.2f} |")
    out.append(f"| **one axis** | **{total + heartbeat:.0f} bits = "
               f"{(total + heartbeat) * RATE_HZ / BITRATE:.1%} of 1 Mbit/s at 1 kHz** |")
    without = total - sum(worst_case_frame_bits(t.length) for t in fr.TELEMETRY_FRAMES)
    out.append(f"| one axis, telemetry off (divider 0) | {without + heartbeat:.0f} bits = "
               f"{(without + heartbeat) * RATE_HZ / BITRATE:.1%} |")
    out.append(f"| each further axis (SYNC is shared) | {total_axis + heartbeat:.0f} bits = "
               f"{(total_axis + heartbeat) * RATE_HZ / BITRATE:.1%} |")
    rig = without + sum(worst_case_frame_bits(spec.length)
                        for spec in (fr.TELEMETRY_A, fr.TELEMETRY_B, fr.RIG_TRUTH))
    out.append(f"| one axis during an experiment (telemetry A+B, RIG_TRUTH) | "
               f"{rig + heartbeat:.0f} bits = {(rig + heartbeat) * RATE_HZ / BITRATE:.1%} |")
    ident = without + sum(worst_case_frame_bits(spec.length)
                          for spec in (fr.TELEMETRY_A, fr.TELEMETRY_B, fr.TELEMETRY_D))
    out.append(f"| one axis during identification (telemetry A+B+D: the encoder) | "
               f"{ident + heartbeat:.0f} bits = {(ident + heartbeat) * RATE_HZ / BITRATE:.1%} |")
    return "\n".join(out)


def did_table() -> str:
    out = ["| DID | name | read | write |", "|---|---|---|---|"]
    writable = {uds.Did.WATCHDOG_TICKS: "uint16", uds.Did.TELEMETRY_DIVIDER: "uint16",
                uds.Did.MOTION_THRESHOLD: "int32", uds.Did.TELEMETRY_FRAMES: "uint8"}
    for did in uds.Did:
        if did == uds.Did.PARAMETER_BASE:
            continue
        out.append(f"| 0x{int(did):04X} | {did.name} | yes | "
                   f"{f'yes ({writable[did]})' if did in writable else 'no'} |")
    for i, name in enumerate(uds.PARAMETER_NAMES):
        out.append(f"| 0x{int(uds.Did.PARAMETER_BASE) + i:04X} | parameter `{name}` (int32) | "
                   f"yes | extended session + security, not while operation enabled |")
    return "\n".join(out)


def generated() -> str:
    return "\n\n".join(("### Cyclic frames", frame_tables(), "### Worst-case bus load",
                        bus_load_table(), "### Data identifiers", did_table()))


if __name__ == "__main__":
    from tools.readme_sections import write_section

    write_section("protocol-tables", generated(), SPEC)
