"""SIGTERM ``fcpid sim`` at random moments and count the runs that do not end.

    python tools/sigterm_stress.py [--runs 20] [--host reading|none] [--limit-s 10]

Each run starts ``fcpid sim --serve-socketcand 127.0.0.1:0`` in its own process. With
``--host reading`` a python-can socketcand host attaches and reads, so the signal lands while
frames are being delivered; with ``none`` it lands while the simulation waits for a client.
After 0.3–1.0 s (uniform) the process gets SIGTERM and has ``--limit-s`` to exit; a run that
does not is killed and counted as hung. Exit status 1 when any run hung.
"""

from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from workbench.simulate import spawned_sim  # noqa: E402


def _reader(bus: can.BusABC, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            bus.recv(0.1)
        except (can.CanError, OSError):  # the simulation went away
            return


def one_run(with_host: bool, limit_s: float, rng: random.Random) -> float | None:
    """Seconds from SIGTERM to exit; None when the process had to be killed."""
    with spawned_sim() as (port, proc):
        bus, stop = None, threading.Event()
        if with_host:
            bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
            threading.Thread(target=_reader, args=(bus, stop), daemon=True).start()
        try:
            time.sleep(rng.uniform(0.3, 1.0))
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=limit_s)
                return time.monotonic() - sent
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                return None
        finally:
            stop.set()
            if bus is not None:
                bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--host", choices=["reading", "none"], default="reading")
    parser.add_argument("--limit-s", type=float, default=10.0,
                        help="seconds a run may take to exit after SIGTERM")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    exits: list[float] = []
    hung = 0
    for n in range(1, args.runs + 1):
        seconds = one_run(args.host == "reading", args.limit_s, rng)
        if seconds is None:
            hung += 1
        else:
            exits.append(seconds)
        print(f"run {n}/{args.runs}: " + ("HUNG, killed" if seconds is None
                                          else f"exited {seconds:.3f} s after SIGTERM"),
              flush=True)
    slowest = f", slowest exit {max(exits):.3f} s" if exits else ""
    print(f"{hung} of {args.runs} hung (host {args.host}){slowest}")
    return 1 if hung else 0


if __name__ == "__main__":
    raise SystemExit(main())
