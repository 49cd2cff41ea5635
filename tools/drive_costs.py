"""What the C drive's boot chain costs on the STM32G474 build: docs/benchmarks.md's table.

    python tools/drive_costs.py [--json FILE]

Runs the drive build (``firmware.build`` target ``stm32g4``) on the emulated board and
reports its flash and static RAM, and the instructions and stack of: a trial boot (the
record write, the slot's hash, the parse), SHA-256 of a whole 16 KiB slot, HMAC-SHA256 of a
security-access seed, and Ed25519 verification of an image digest (the check after a
download). Cycles are given at 1.5 per instruction, time at 168 MHz.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey  # noqa: E402

from firmware.crypto import CortexM4Crypto  # noqa: E402
from firmware.stm32g4 import EmulatedG4Board  # noqa: E402
from firmware_sim.drive import boot  # noqa: E402
from firmware_sim.flash import SLOT_BASE, SLOT_SIZE, Flash, image_digest, slot_bytes  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.params import REFERENCE_PARAMS, load_params  # noqa: E402
from protocol.signing import raw_public_key  # noqa: E402

CYCLES_PER_INSTRUCTION = 1.5
CLOCK_HZ = 168_000_000


def _trial_flash() -> tuple[Flash, tuple[int, int]]:
    """A drive's flash with the factory image confirmed in A and a download on trial in B."""
    image = build_controller_image(load_params(REFERENCE_PARAMS))
    data = image.to_bytes()
    flash = Flash(None)
    boot.install(flash, data, 0)
    boot.erase_slot(flash, 1, 0)
    flash.program(SLOT_BASE[1], data)
    boot.arm_trial(flash, 1, 0, image_digest(slot_bytes(flash, 1)))
    return flash, (image.header.hardware_id, image.header.axis_id)


def costs() -> dict[str, dict[str, int]]:
    flash, identity = _trial_flash()
    board = EmulatedG4Board(flash)
    board.paint_stack()
    result = board.boot(identity)
    if result is None or result.status != "ok":
        raise RuntimeError(f"the trial boot did not boot: {result}")
    figures = {"trial boot": {"instructions": result.instructions,
                              "stack_bytes": board.stack_bytes()}}
    crypto = CortexM4Crypto()
    key = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
    digest = bytes(32)
    for name, run in (
            ("SHA-256 of a 16 KiB slot", lambda: crypto.sha256(bytes(SLOT_SIZE))),
            ("HMAC-SHA256 of a 16-byte seed", lambda: crypto.hmac_sha256(bytes(32), bytes(16))),
            ("Ed25519 verification", lambda: crypto.ed25519_verify(
                key.sign(digest), digest, raw_public_key(key)))):
        run()
        figures[name] = {"instructions": crypto.instructions, "stack_bytes": crypto.stack_bytes}
    return {"sizes": board.sizes(), "operations": figures}


def table(figures: dict) -> str:
    lines = ["| operation | instructions | ms at 168 MHz (1.5 cycles/instr.) | stack, bytes |",
             "|---|---|---|---|"]
    for name, f in figures["operations"].items():
        ms = f["instructions"] * CYCLES_PER_INSTRUCTION / CLOCK_HZ * 1e3
        lines.append(f"| {name} | {f['instructions']} | {ms:.2f} | {f['stack_bytes']} |")
    sizes = figures["sizes"]
    lines.append(f"\nflash {sizes['flash']} bytes, static RAM {sizes['ram_static']} bytes")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args()
    figures = costs()
    print(table(figures))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
