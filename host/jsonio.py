"""Strict JSON output for every host document (reports, benchmarks, results), and the atomic
file write every output file goes through."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf) replaced by None: strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # numpy scalars
        return json_safe(value.item())
    return value


def write_json(path: str, document: dict[str, Any]) -> None:
    """Write ``document`` as strict JSON (non-finite numbers become null) to ``path`` ('-' is
    standard output), creating parent dirs."""
    text = json.dumps(json_safe(document), indent=2, sort_keys=False, allow_nan=False) + "\n"
    if path == "-":
        sys.stdout.write(text)
        return
    write_atomically(Path(path), text)


def write_atomically(target: Path, data: bytes | str, mode: int | None = None) -> None:
    """Write ``data`` (text as UTF-8) to ``target`` through a fresh temporary file beside it,
    creating parent dirs: a reader never sees half a file, an interrupted write leaves the old
    one and no temporary file. ``mode``: the file's permissions (default: what the umask
    leaves of 0666, as for any file the user creates).

    The temporary file gets a new random name, created exclusively without following links
    (:func:`tempfile.mkstemp`), so nothing planted beside the target can redirect the write;
    the rename replaces ``target`` itself, a link there included, never what a link points
    to."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fchmod(fh.fileno(), _default_mode() if mode is None else mode)
            os.fsync(fh.fileno())  # the data on disk before the name points at it
        os.replace(tmp, target)
    except BaseException:  # KeyboardInterrupt and SystemExit too: never leave the temp file
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _default_mode() -> int:
    """0666 less the process's umask: the mode ``open()`` would have given a new file."""
    try:  # Linux states it without changing it (os.umask would, for every thread)
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask
