"""Start ``fcpid sim`` in its own process for tests, with its stderr kept in a file."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from workbench.simulate import spawned_sim

ROOT = Path(__file__).resolve().parents[2]
STILL = ROOT / "tests" / "data" / "still_platform.toml"


@contextmanager
def sim_process(tmp_path: Path, *extra: str, name: str = "sim"
                ) -> Iterator[tuple[int, subprocess.Popen, Path]]:
    """(port, process, path of its --json report); stderr goes to ``NAME.stderr``."""
    stats = tmp_path / f"{name}.json"
    with (tmp_path / f"{name}.stderr").open("w") as log,  \
            spawned_sim("--platform", str(STILL), "--json", str(stats), *extra,
                        stderr=log) as (port, proc):
        yield port, proc, stats


def bus_args(port: int) -> list[str]:
    return ["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]
