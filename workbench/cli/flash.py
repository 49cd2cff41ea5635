"""``fcpid flash``: deploy an image to a drive (verified, A/B slots, trial boot)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from rich.progress import BarColumn, Progress, TextColumn

from host.jsonio import write_json
from workbench.cli.common import (
    EXIT_FAILED,
    EXIT_IMAGE_REFUSED,
    add_bus_options,
    err,
    error,
    out,
    output_file,
    require_bus,
    tagged,
)


def cmd_flash(args: argparse.Namespace) -> int:
    from host.bus import open_bus
    from host.client import DriveClient, DriveError
    from host.flash import ImageRefused, await_confirmation, check_compatible, flash_image
    from host.keys import access_secret
    from workbench.inspect import read_image_file

    data = read_image_file(args.image)
    require_bus(args, "fcpid flash")
    secret = None if args.dry_run else access_secret(args.keys, "fcpid flash")
    bus = open_bus(args)
    try:
        with DriveClient(bus, args.node, access_secret=secret, timeout_s=5.0) as client:
            if args.dry_run:
                result = check_compatible(client, data)
                out.print("compatible" if result["compatible"] else
                          tagged("not compatible", "red", ": " + "; ".join(result["problems"])))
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


def add_parser(verbs: argparse._SubParsersAction) -> None:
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
    fl.add_argument("--json", metavar="FILE", type=output_file,
                    help="write the result as JSON")
    add_bus_options(fl)
    fl.set_defaults(func=cmd_flash)
