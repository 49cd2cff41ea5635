"""What ``fcpid sim`` starts: the platform and drive nodes on a simulated bus, with ports."""

from __future__ import annotations

import ipaddress
import os
import queue
import re
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from firmware_sim.drive.config import DriveConfig
from firmware_sim.flash import Flash, Provisioning
from firmware_sim.netsim import DriveFactory, Network
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.runner import Port, RunnerStats
from host.image_builder import build_controller_image
from host.keys import ACCESS_SECRET, SIGNING_PUB, KeyFileError, load_access_secret, load_public_key
from host.params import REFERENCE_PARAMS, load_params
from protocol.frames import HOST_BUS
from protocol.image import ControllerImage, parse_image
from protocol.signing import fingerprint, key_hash

DEFAULT_SOCKETCAND_PORT = 29536


def parse_endpoint(text: str) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (host defaults to 127.0.0.1)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--serve-socketcand: {text!r} is not [HOST:]PORT") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--serve-socketcand: port {number} out of range")
    return host or "127.0.0.1", number


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def node_images(nodes: list[int], image_path: str | None, params_path: str | None
                ) -> dict[int, ControllerImage]:
    """One image per node: the given image file, or built from params (default Table 1),
    with the node id as the image's axis id."""
    if image_path:
        image = parse_image(Path(image_path).read_bytes())
        return {n: image for n in nodes}
    params = load_params(params_path or REFERENCE_PARAMS)
    return {n: build_controller_image(replace(params, axis_id=n)) for n in nodes}


def load_provisioning(directory: str | Path, allow_lower_security_counter: bool = False
                      ) -> Provisioning:
    """What ``fcpid sim --provision DIR`` gives its drives: ``signing.pub`` and
    ``access.secret`` of a key directory (never ``signing.key``: a drive only verifies)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise KeyFileError(f"--provision {directory}: no such key directory (fcpid keys "
                           "generate DIR makes one)")
    return Provisioning(load_public_key(directory / SIGNING_PUB),
                        load_access_secret(directory / ACCESS_SECRET),
                        allow_lower_security_counter)


def build_network(platform: PlatformConfig, nodes: list[int], image_path: str | None = None,
                  params_path: str | None = None, flash_path: str | None = None,
                  provisioning: Provisioning | None = None,
                  rig_links: bool | None = None,
                  note: Callable[[str], None] = lambda _text: None,
                  drive: str | None = None) -> Network:
    """The network ``fcpid sim`` runs; with ``provisioning`` every drive gets those keys
    (without, they are unprovisioned: no security access, so no flashing and no parameter
    writes); ``rig_links``: each axis's plant frames on a link of its own, off the host bus
    (None: for more than one axis); ``note`` hears what was changed on the way (a flash file's
    mode narrowed); ``drive``: which drive firmware runs, "python" (firmware_sim's) or "c"
    (firmware/'s, on host boards: :func:`drive_factory`); None: :func:`default_drive`."""
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"--node given twice: {nodes}")
    for n in nodes:
        if not 1 <= n <= 127:
            raise ValueError(f"--node {n}: node ids are 1..127")
    flashes = None
    if flash_path:
        flashes = {n: _flash_file(flash_path if len(nodes) == 1 else f"{flash_path}.node{n}",
                                  provisioning, note)
                   for n in nodes}
    return Network(platform, node_images(nodes, image_path, params_path), flashes=flashes,
                   provisioning={n: provisioning for n in nodes} if provisioning else None,
                   rig_links=rig_links, drive_factory=drive_factory(drive))


DRIVES = ("python", "c")
"""The drive firmwares ``fcpid sim --drive`` runs: the Python drive (the reference model) and
the C drive (firmware/src/, built for the host)."""


def default_drive() -> str:
    """``FCPID_DRIVE`` if set (so a whole test run or demo can be put on the C drive), else
    "python", the reference model."""
    return os.environ.get("FCPID_DRIVE") or "python"


def drive_factory(drive: str | None = None) -> DriveFactory | None:
    """How :class:`Network` makes a drive of firmware ``drive`` (None: :func:`default_drive`;
    the Python drive is Network's own default)."""
    drive = drive or default_drive()
    if drive == "python":
        return None
    if drive != "c":
        raise ValueError(f"--drive {drive}: the drives are {', '.join(DRIVES)}")
    from firmware.node import CDriveNode  # needs the c extra (the compiler package)

    def make(image: ControllerImage, config: DriveConfig,
             transmit: Callable[[int, bytes, int], None], flash: Flash | None) -> CDriveNode:
        return CDriveNode(image, config, transmit, flash)

    return make


def run_report(network: Network, stats: RunnerStats, ports: list[Port]) -> dict[str, Any]:
    """What a finished ``fcpid sim`` run reports (its ``--json`` document): ticks and times,
    bus loads (mean, and the busiest period on the host bus), each drive's state and
    counters, each port's counters."""
    return {"ticks": stats.ticks, "sim_time_s": stats.ticks * network.period_ns * 1e-9,
            "wall_s": stats.wall_s, "paused_s": stats.paused_s,
            "missed_deadlines": stats.missed_deadlines, "inbound_frames": stats.inbound_frames,
            "inbound_rejected": stats.inbound_rejected, "bus_load": network.bus.load,
            "bus_load_peak_period": network.load()[HOST_BUS]["peak_period"],
            "channels": network.load(),
            "drives": {n: {"state": d.state.name, "ticks": d.counters.ticks,
                           "missed_sensor": d.counters.missed_sensor,
                           "faults": d.counters.faults} for n, d in network.drives.items()},
            "ports": {port.name: port.counters for port in ports}}


def _flash_file(path: str, provisioning: Provisioning | None,
                note: Callable[[str], None]) -> Flash:
    """The drive's flash kept in ``path``: created erased (mode 0600) when missing, and the
    drive then gets the factory image. ValueError, the file left as it is, for a file that is
    not a drive's flash, and for a provisioned flash without ``provisioning``: the keys a
    drive runs with are always the command line's (a drive it provisions is rewritten with
    them). An existing file readable by others is narrowed to 0600: it holds the access
    secret (``note`` is told)."""
    from firmware_sim.flash import legacy_boot_record, read_boot_record, read_provisioning

    existed = Path(path).exists()
    flash = Flash(path)  # ValueError for a file of the wrong size
    if existed and read_boot_record(flash)[0] is None and any(b != 0xFF for b in flash.data):
        what = ("a flash file of an older fcpid (its boot record has no verified digests, so "
                "nothing in it may boot)" if legacy_boot_record(flash)
                else "not a drive's flash file (no valid boot record, and not erased)")
        raise ValueError(f"{path}: {what}; it was left as it is. Give another file, or remove "
                         "this one to start from the factory image")
    held = read_provisioning(flash)
    if held is not None and provisioning is None:
        raise ValueError(f"{path} is a provisioned drive's flash ({describe_provisioning(held)})"
                         ": start it with --provision DIR (its keys, or new ones that replace "
                         "them); it was left as it is")
    mode = stat.S_IMODE(Path(path).stat().st_mode)
    if mode & 0o077:
        Path(path).chmod(0o600)
        note(f"{path}: mode {mode:04o} narrowed to 0600 (it holds the drive's access secret)")
    return flash


def describe_provisioning(provisioning: Provisioning | None) -> str:
    """One line for people: which key a drive's images must be signed by, and whether it takes
    a lower security counter."""
    if provisioning is None:
        return "unprovisioned: nothing can unlock it, so nothing can flash it or write to it"
    lower = ("lower security counters ALLOWED (deliberate downgrades)"
             if provisioning.allow_lower_security_counter else "lower security counters refused")
    return (f"images signed by key {fingerprint(key_hash(provisioning.signing_public_key))}, "
            f"{lower}")


@contextmanager
def spawned_sim(*args: str, stderr: IO[str] | int = subprocess.DEVNULL,
                start_timeout_s: float = 30.0) -> Iterator[tuple[int, subprocess.Popen]]:
    """``fcpid sim --serve-socketcand 127.0.0.1:0 ARGS`` in its own process: yields (port,
    process) once it listens, and terminates it on exit. Its stdout is read to the end by a
    thread: a wait for the listening line never outlasts ``start_timeout_s``, and the process
    never blocks on a full pipe."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.cli", "sim", "--serve-socketcand", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE, stderr=stderr, text=True)
    lines: queue.Queue[str | None] = queue.Queue()

    def read_stdout() -> None:
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read_stdout, daemon=True, name="fcpid-sim-stdout").start()
    try:
        deadline = time.monotonic() + start_timeout_s
        port = None
        while port is None:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                raise RuntimeError(f"fcpid sim did not start listening within "
                                   f"{start_timeout_s:g} s") from None
            if line is None:  # its stdout closed: it is exiting
                try:
                    code = proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    code = None
                raise RuntimeError(f"fcpid sim did not start listening (exit code {code})")
            match = re.search(r"socketcand on 127\.0\.0\.1:(\d+)", line)
            port = int(match.group(1)) if match else None
        yield port, proc
    finally:
        failing = sys.exc_info()[1]  # the caller's own error, if any: that is the news
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()  # never leave a simulation running behind the caller
                proc.wait()
                if failing is None:
                    raise RuntimeError("fcpid sim did not stop within 30 s of SIGTERM; "
                                       "killed") from None
