"""The C port's cost on a Cortex-M4, over every conformance vector: docs/benchmarks.md's table.

    python tools/firmware_costs.py [--json FILE]

Replays each ``tests/vectors/IMAGE__SEQUENCE.csv`` on the emulated Cortex-M4 (as ``fcpid image
replay --engine cortex-m4`` does) and reports, per image, the instructions per tick (worst and
mean over all its sequences' ticks) and the program's flash and RAM; for the observer images
also the same inputs with the OBSERVER flag cleared (docs/firmware.md's table).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from protocol.image import ControllerImage, FeatureFlag, parse_image  # noqa: E402
from tools.gen_vectors import DEFAULT_OUT  # noqa: E402
from workbench.replay import read_inputs, replay  # noqa: E402

IMAGES = ("fcpid", "pid", "tight", "presliding", "presliding_tight", "observer",
          "observer_zoh", "observer_extreme")
"""Every image of tests/vectors (the test checks that none is left out)."""
PERIOD_CYCLES = 168_000
"""A 1 ms period at 168 MHz."""


OBSERVER_IMAGES = ("observer", "observer_zoh", "observer_extreme")
"""The images with the OBSERVER flag: measured with it and, over the same inputs, without."""


def _replay_costs(image: ControllerImage, paths: list[Path]) -> dict[str, Any]:
    """Instructions per tick (worst, mean) and memory of ``image`` over the input files."""
    worst, total, ticks, figures = 0, 0.0, 0, {}
    for path in paths:
        result = replay(image, read_inputs(path), "cortex-m4")
        m = result.measurements
        worst = max(worst, m["instructions_per_tick"]["max"])
        total += m["instructions_per_tick"]["mean"] * len(result.rows)
        ticks += len(result.rows)
        figures = {k: max(figures.get(k, 0), v) for k, v in m.items() if k.endswith("_bytes")}
    figures["ram_bytes"] = figures["data_bytes"] + figures["bss_bytes"] + figures["stack_bytes"]
    return {"ticks": ticks, "instructions_max": worst, "instructions_mean": total / ticks,
            **figures}


def costs(vectors: Path = DEFAULT_OUT) -> dict[str, dict]:
    return {name: _replay_costs(parse_image((vectors / f"{name}.fcpimg").read_bytes()),
                                sorted(vectors.glob(f"{name}__*.csv"))) for name in IMAGES}


def observer_costs(vectors: Path = DEFAULT_OUT) -> dict[str, dict]:
    """Per observer image: its states and the instructions per tick (worst, mean) over its
    vectors' inputs with the OBSERVER flag ("on") and with the flag cleared ("off"): what
    the observer itself costs."""
    out = {}
    for name in OBSERVER_IMAGES:
        on = parse_image((vectors / f"{name}.fcpimg").read_bytes())
        flags = on.coefficients.flags & ~FeatureFlag.OBSERVER
        off = replace(on, coefficients=replace(on.coefficients, flags=flags), _encoded=b"")
        paths = sorted(vectors.glob(f"{name}__*.csv"))
        out[name] = {"states": on.observer.states, **{
            label: {k: v for k, v in _replay_costs(image, paths).items()
                    if k.startswith("instructions_")} for label, image in (("on", on),
                                                                          ("off", off))}}
    return out


def observer_table(figures: dict[str, dict]) -> str:
    lines = ["| image | states | instructions per tick with the observer, max / mean | the same "
             "inputs without it, max / mean | the observer's share, mean |",
             "|---|---|---|---|---|"]
    for name, f in figures.items():
        on, off = f["on"], f["off"]
        lines.append(
            f"| {name} | {f['states']} | {on['instructions_max']} / "
            f"{on['instructions_mean']:.0f} | {off['instructions_max']} / "
            f"{off['instructions_mean']:.0f} | "
            f"{on['instructions_mean'] - off['instructions_mean']:.0f} |")
    return "\n".join(lines)


PARSER_SYMBOLS = ("fcpid_image_", "fcpid_decode_", "fcpid_crc32", "coefficients_ok",
                  "direction_ok", "magnitudes_ok", "observer_ok", "parse_trailer")


def code_breakdown() -> dict[str, int]:
    """Bytes of code per part of the Cortex-M4 program (by function symbol)."""
    from firmware.build import artefact
    from firmware.cortex_m4 import ElfInfo

    parts = {"tick": 0, "image parser": 0, "compiler runtime (64-bit division)": 0,
             "start-up and vectors": 0}
    seen = set()
    for name, (value, size, is_function) in ElfInfo.read(artefact("cortex-m4")).symbols.items():
        if not is_function or not size or value in seen:
            continue  # aliases (compiler_rt.int.__udivmoddi4 and __udivmoddi4) counted once
        seen.add(value)
        if name.startswith(("__", "compiler_rt.")):
            parts["compiler runtime (64-bit division)"] += size
        elif name.startswith(("fcpid_m4_", "Reset_Handler")):
            parts["start-up and vectors"] += size
        elif name.startswith(PARSER_SYMBOLS):
            parts["image parser"] += size
        else:
            parts["tick"] += size
    return parts


def table(figures: dict[str, dict]) -> str:
    lines = ["| image | ticks | instructions per tick, max / mean | max at 1.5 cycles/instr., "
             "% of 1 ms at 168 MHz | .text | .rodata | RAM: data + bss + tick stack |",
             "|---|---|---|---|---|---|---|"]
    for name, f in figures.items():
        share = f["instructions_max"] * 1.5 / PERIOD_CYCLES
        lines.append(
            f"| {name} | {f['ticks']} | {f['instructions_max']} / {f['instructions_mean']:.0f} "
            f"| {share:.2%} | {f['text_bytes']} | {f['rodata_bytes']} | {f['data_bytes']} + "
            f"{f['bss_bytes']} + {f['stack_bytes']} = {f['ram_bytes']} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    figures = costs()
    print(table(figures))
    observer = observer_costs()
    print("\n" + observer_table(observer))
    parts = code_breakdown()
    print("\ncode: " + ", ".join(f"{name} {size} bytes" for name, size in parts.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"images": figures, "observer": observer,
                                               "code_bytes": parts}, indent=2) + "\n",
                                   encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
