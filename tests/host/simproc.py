"""Start ``fcpid sim`` in its own process, serving socketcand on a free loopback port."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STILL = ROOT / "tests" / "data" / "still_platform.toml"


@contextmanager
def sim_process(tmp_path: Path, *extra: str, name: str = "sim"
                ) -> Iterator[tuple[int, subprocess.Popen, Path]]:
    stats = tmp_path / f"{name}.json"
    log_path = tmp_path / f"{name}.stderr"
    with log_path.open("w") as log:  # a file, never a pipe nobody reads
        proc = subprocess.Popen(
            [sys.executable, "-m", "host.cli", "sim", "--platform", str(STILL),
             "--serve-socketcand", "127.0.0.1:0", "--json", str(stats), *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            deadline = time.monotonic() + 30
            port = None
            while port is None and time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                match = re.search(r"socketcand on 127\.0\.0\.1:(\d+)", line)
                if match:
                    port = int(match.group(1))
            if port is None:
                raise RuntimeError(f"fcpid sim did not start: {log_path.read_text()}")
            yield port, proc, stats
        finally:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=20)


def bus_args(port: int) -> list[str]:
    return ["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]
