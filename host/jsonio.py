"""Strict JSON output for every host document (reports, benchmarks, results), and the atomic
file write every output file goes through."""

from __future__ import annotations

import json
import math
import sys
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


def write_atomically(target: Path, data: bytes | str) -> None:
    """Write ``data`` (text as UTF-8) to ``target`` through a temporary file beside it, creating
    parent dirs: a reader never sees half a file, an interrupted write leaves the old one."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    if isinstance(data, str):
        tmp.write_text(data, encoding="utf-8")
    else:
        tmp.write_bytes(data)
    tmp.replace(target)
