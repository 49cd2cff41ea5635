"""``fcpid image replay``: run an image over a file of tick inputs on one of the engines.

The input file holds the input columns of the conformance vectors (``tests/vectors/README.md``):
``tick,gyro_q31,mode,ref,pos_ref`` and optionally ``base_rate_q31`` (0 when absent), in any
order, other columns ignored (so a vector file is an input file); ``#`` lines are comments.
The output is a vector file: the same bytes whichever engine ran, since all are bit-exact.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_sim.engines import check_engine, engine_module, new_controller
from firmware_sim.vectors import COLUMNS, INPUT_COLUMNS, OUTPUT_COLUMNS, STATE_COLUMNS
from protocol.image import ControllerImage
from protocol.scaling import INT32_MAX, INT32_MIN, INT64_MAX, INT64_MIN

REQUIRED_COLUMNS = ("tick", "gyro_q31", "mode", "ref", "pos_ref")
OPTIONAL_COLUMNS = ("base_rate_q31",)
TICK_ARGUMENTS = ("gyro_q31", "mode", "ref", "pos_ref", "base_rate_q31")
"""The arguments of a tick, in the order of FcpidController.tick."""
_RANGES = {"gyro_q31": (INT32_MIN, INT32_MAX), "mode": (INT32_MIN, INT32_MAX),
           "ref": (INT32_MIN, INT32_MAX), "pos_ref": (INT64_MIN, INT64_MAX),
           "base_rate_q31": (INT32_MIN, INT32_MAX)}
"""The C types of fcpid_tick's arguments (int32, pos_ref int64)."""
_CONTROLLER_FIELDS = OUTPUT_COLUMNS + tuple(c.removeprefix("state_") for c in STATE_COLUMNS)
"""Controller attributes of the non-input columns, in column order."""


class InputFileError(ValueError):
    """The input file does not follow the format (the message names file and line)."""


@dataclass(frozen=True)
class ReplayInputs:
    """Every tick's arguments, in :data:`TICK_ARGUMENTS` order."""

    ticks: list[tuple[int, int, int, int, int]]
    has_base_rate: bool


def read_inputs(path: Path) -> ReplayInputs:
    """Parse and check an input file; :class:`InputFileError` says where it deviates."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read ({exc})") from None
    header: list[str] | None = None
    index: list[int | None] = []
    ticks: list[tuple[int, int, int, int, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.startswith("#") or not line.strip():
            continue
        fields = line.split(",")
        if header is None:
            header = [f.strip() for f in fields]
            missing = [c for c in REQUIRED_COLUMNS if c not in header]
            if missing:
                raise InputFileError(f"{path}:{lineno}: no column {', '.join(missing)} (the "
                                     f"header needs {','.join(REQUIRED_COLUMNS)})")
            index = [header.index(c) if c in header else None for c in
                     ("tick", *TICK_ARGUMENTS)]
            continue
        if len(fields) != len(header):
            raise InputFileError(f"{path}:{lineno}: {len(fields)} fields, the header has "
                                 f"{len(header)}")
        try:
            values = [0 if i is None else int(fields[i]) for i in index]
        except ValueError:
            raise InputFileError(f"{path}:{lineno}: a field is not a decimal integer") from None
        if values[0] != len(ticks):
            raise InputFileError(f"{path}:{lineno}: tick is {values[0]}, expected {len(ticks)} "
                                 "(ticks count 0, 1, 2, ... from reset)")
        for name, value in zip(TICK_ARGUMENTS, values[1:], strict=True):
            lo, hi = _RANGES[name]
            if not lo <= value <= hi:
                raise InputFileError(f"{path}:{lineno}: {name} {value} does not fit its C type "
                                     f"[{lo}, {hi}]")
        ticks.append((values[1], values[2], values[3], values[4], values[5]))
    if header is None or not ticks:
        raise InputFileError(f"{path}: no ticks (a header line "
                             f"{','.join(REQUIRED_COLUMNS)}, then one line per tick)")
    return ReplayInputs(ticks, has_base_rate=index[-1] is not None)


@dataclass
class ReplayResult:
    """The vector rows of a replay, and what the engine measured."""

    engine: str
    rows: list[tuple[int, ...]]
    measurements: dict[str, Any] = field(default_factory=dict)


def _input_row(n: int, args: tuple[int, int, int, int, int]) -> list[int]:
    named = dict(zip(TICK_ARGUMENTS, args, strict=True), tick=n)
    return [named[c] for c in INPUT_COLUMNS]


def _rows_ticking(ctl: Any, inputs: ReplayInputs) -> Iterator[tuple[int, ...]]:
    for n, args in enumerate(inputs.ticks):
        ctl.tick(*args)
        yield (*_input_row(n, args), *(int(getattr(ctl, f)) for f in _CONTROLLER_FIELDS))


def _replay_host_c(image: ControllerImage, inputs: ReplayInputs) -> Iterator[tuple[int, ...]]:
    import numpy as np

    host = engine_module("c")
    table = np.array(inputs.ticks, dtype=np.int64).reshape(-1, len(TICK_ARGUMENTS))
    arr = np.zeros(len(table), dtype=host.input_dtype())
    for j, name in enumerate(TICK_ARGUMENTS):
        arr[name] = table[:, j]
    n = 0
    for after in host.run_ticks(host.HostController(image), arr):
        cols = [after[f].astype(np.int64) for f in _CONTROLLER_FIELDS]
        for k, values in enumerate(zip(*(c.tolist() for c in cols), strict=True)):
            yield (*_input_row(n + k, inputs.ticks[n + k]), *values)
        n += len(after)


def replay(image: ControllerImage, inputs: ReplayInputs, engine: str) -> ReplayResult:
    """Run ``inputs`` from reset on ``engine``: python and cortex-m4 tick by tick, c many ticks
    per call. For cortex-m4 the measurements are the instructions per tick (max, mean) and
    the program's flash and RAM (data + bss + the ticks' measured stack)."""
    check_engine(engine)
    if engine == "c":
        return ReplayResult(engine, list(_replay_host_c(image, inputs)))
    if engine == "python":
        return ReplayResult(engine, list(_rows_ticking(new_controller(image, engine), inputs)))
    ctl: Any = new_controller(image, engine, count_instructions=True)
    rows = list(_rows_ticking(ctl, inputs))
    mem = ctl.cpu.memory()
    measurements = {
        "instructions_per_tick": {"max": ctl.costs.max, "mean": ctl.costs.mean},
        "text_bytes": mem.text_bytes, "ram_bytes": mem.ram_bytes,
        "rodata_bytes": mem.rodata_bytes, "data_bytes": mem.data_bytes,
        "bss_bytes": mem.bss_bytes, "stack_bytes": mem.stack_bytes,
        "boot_stack_bytes": ctl.cpu.boot_stack_bytes,
    }
    return ReplayResult(engine, rows, measurements)


def output_text(image_name: str, image: ControllerImage, inputs_name: str,
                rows: list[tuple[int, ...]]) -> str:
    """The vector file of a replay (no engine named in it: every engine writes these bytes)."""
    from firmware_sim.vectors import format_vector

    if len(COLUMNS) != len(INPUT_COLUMNS) + len(_CONTROLLER_FIELDS):
        raise AssertionError("vector columns and controller fields disagree")
    return format_vector(image_name, image.crc32, f"replay of {inputs_name}", rows)
