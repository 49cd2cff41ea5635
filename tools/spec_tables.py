"""Generate the frame, identifier, DID and bus-load tables of protocol/SPEC.md from the
definitions in ``protocol`` (one definition per fact).

    python tools/spec_tables.py       # print them
    python tools/readme_sections.py   # rewrite protocol/SPEC.md's generated section with them
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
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
    out = ["| frame | identifier | bytes | sender | period | bus | on a real drive's bus | "
           "meaning |", "|---|---|---|---|---|---|---|---|"]
    for spec in fr.CYCLIC_FRAMES:
        ident = "0x080" if spec.function is None else f"0x{int(spec.function):03X} + node"
        buses = " and ".join("rig links" if b == fr.RIG_BUS else "host" for b in spec.buses)
        real = "no (emulator only)" if spec.emulator_only else "yes"
        out.append(f"| {spec.name} | {ident} | {spec.length} | {spec.sender} | {spec.period} "
                   f"| {buses} | {real} | {spec.doc} |")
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


def _bits(*specs: fr.FrameSpec) -> int:
    return sum(worst_case_frame_bits(spec.length) for spec in specs)


HEARTBEAT_PERIODS = 100
"""A drive's heartbeat interval in periods (firmware_sim's DriveConfig default)."""


@dataclass(frozen=True)
class Schedule:
    """One bus configuration: frames every period; ``streaming`` axes with the default
    telemetry (A and B every :data:`protocol.frames.TELEMETRY_DIVIDER_DEFAULT` periods, the
    axes' phases distinct); ``heartbeats`` drives (each in a period of its own)."""

    label: str
    every_period: tuple[fr.FrameSpec, ...]
    streaming: int
    heartbeats: int

    def mean_bits(self) -> float:
        return (_bits(*self.every_period)
                + self.streaming * _bits(fr.TELEMETRY_A, fr.TELEMETRY_B)
                / fr.TELEMETRY_DIVIDER_DEFAULT
                + self.heartbeats * _bits(fr.HEARTBEAT) / HEARTBEAT_PERIODS)

    def busiest_bits(self) -> int:
        """The every-period frames and one axis's decimated telemetry, or a heartbeat."""
        streamed = _bits(fr.TELEMETRY_A, fr.TELEMETRY_B) if self.streaming else 0
        beat = _bits(fr.HEARTBEAT) if self.heartbeats else 0
        return _bits(*self.every_period) + max(streamed, beat)


def _share(bits: float) -> str:
    return f"{bits * RATE_HZ / BITRATE:.1%}"


INVESTIGATED = (fr.TELEMETRY_A, fr.TELEMETRY_B)
SCHEDULES = (
    Schedule("three axes, host bus (plant frames on the rig links): telemetry A+B at 250 Hz "
             "per axis", (fr.SYNC,), 3, 3),
    Schedule("three axes, host bus, one axis under investigation: its A+B every period",
             (fr.SYNC, *INVESTIGATED), 2, 3),
    Schedule("... and the emulator's RIG_TRUTH for it (experiments)",
             (fr.SYNC, *INVESTIGATED, fr.RIG_TRUTH), 2, 3),
    Schedule("... the axis under investigation with all four telemetry frames every period, "
             "no RIG_TRUTH (over budget: a bench with fewer axes)",
             (fr.SYNC, *fr.TELEMETRY_FRAMES), 2, 3),
    Schedule("one rig link (emulator only): SYNC, sensor, actuator",
             (fr.SYNC, fr.SENSOR, fr.ACTUATOR), 0, 0),
    Schedule("one axis, one bus (the default for one axis: plant frames on the host bus)",
             (fr.SYNC, fr.SENSOR, fr.ACTUATOR), 1, 1),
    Schedule("one axis, one bus, during an experiment (A+B every period, RIG_TRUTH)",
             (fr.SYNC, fr.SENSOR, fr.ACTUATOR, *INVESTIGATED, fr.RIG_TRUTH), 0, 1),
    Schedule("one axis, one bus, during identification (A+B+D every period: the encoder)",
             (fr.SYNC, fr.SENSOR, fr.ACTUATOR, *INVESTIGATED, fr.TELEMETRY_D), 0, 1),
    Schedule("one axis, one bus, every frame every period (no heartbeat phases)",
             (fr.SYNC, fr.SENSOR, fr.ACTUATOR, *fr.TELEMETRY_FRAMES), 0, 1),
)
"""The configurations SPEC.md states (the default heartbeat phases keep at most one frame of
telemetry or one heartbeat of the decimated axes in any period)."""


def bus_load_table() -> str:
    out = ["| frame | worst-case bits incl. stuffing and intermission |", "|---|---|"]
    for spec in fr.CYCLIC_FRAMES:
        out.append(f"| {spec.name} | {worst_case_frame_bits(spec.length)} |")
    out += ["", "| configuration (1 Mbit/s, T = 1 ms, worst-case stuffing) | mean bits per "
            "period | mean load | busiest period |", "|---|---|---|---|"]
    for schedule in SCHEDULES:
        mean = schedule.mean_bits()
        out.append(f"| {schedule.label} | {mean:.1f} | {_share(mean)} | "
                   f"{_share(schedule.busiest_bits())} |")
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
    for name, number in uds.PARAMETER_DIDS.items():
        out.append(f"| 0x{number:04X} | parameter `{name}` (int32) | "
                   f"yes | extended session + security, not while operation enabled |")
    return "\n".join(out)


def generated() -> str:
    return "\n\n".join(("### Cyclic frames", frame_tables(), "### Worst-case bus load",
                        bus_load_table(), "### Data identifiers", did_table()))


if __name__ == "__main__":
    print(generated())
