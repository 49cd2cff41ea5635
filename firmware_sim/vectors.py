"""Conformance vector files: every tick's inputs, outputs and carried state, as CSV.

Format (documented for C ports in ``tests/vectors/README.md``): UTF-8 text; lines starting with
``#`` are comments (the first names the image file and its CRC-32); then one header line of
column names; then one line per tick of comma-separated decimal integers. Columns are
:data:`INPUT_COLUMNS`, then :data:`OUTPUT_COLUMNS` (that tick's values), then
:data:`STATE_COLUMNS` (the state after the tick). A controller conforms when, fed the input
columns tick by tick from reset, it reproduces every other column exactly.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.controller import FcpidController
from protocol.image import ControllerImage

INPUT_COLUMNS = ("tick", "gyro_q31", "mode", "ref", "pos_ref", "base_rate_q31")
OUTPUT_COLUMNS = tuple(FcpidController.TELEMETRY_FIELDS)
STATE_COLUMNS = tuple(
    f"state_{name}" for name in FcpidController.STATE_FIELDS
    if name not in FcpidController.TELEMETRY_FIELDS
)
COLUMNS = INPUT_COLUMNS + OUTPUT_COLUMNS + STATE_COLUMNS


@dataclass(frozen=True)
class TickInput:
    """One tick's inputs: gyro (Q31 speed), mode, reference, position target (int64 units)."""

    gyro_q31: int
    mode: int
    ref: int
    pos_ref: int = 0
    base_rate_q31: int = 0


def record_row(tick: int, inp: TickInput, ctl: FcpidController) -> tuple[int, ...]:
    """The vector row of a tick that ``ctl`` has just run on ``inp``."""
    telemetry = ctl.telemetry()
    state = ctl.state()
    return (
        tick, inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref, inp.base_rate_q31,
        *(telemetry[c] for c in OUTPUT_COLUMNS),
        *(state[c.removeprefix("state_")] for c in STATE_COLUMNS),
    )


def run_vector(image: ControllerImage, inputs: Iterable[TickInput],
               controller: type[FcpidController] = FcpidController
               ) -> Iterator[tuple[int, ...]]:
    """Run a fresh ``controller`` (the reference tick, or another implementation of it) over
    ``inputs``, yielding every tick's row."""
    ctl = controller(image)
    for n, inp in enumerate(inputs):
        ctl.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref, inp.base_rate_q31)
        yield record_row(n, inp, ctl)


def format_vector(image_name: str, image_crc32: int, comment: str,
                  rows: Iterable[tuple[int, ...]]) -> str:
    """The text of a vector file."""
    buf = io.StringIO()
    buf.write(f"# image: {image_name} crc32: 0x{image_crc32:08x}\n")
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    buf.write(",".join(COLUMNS) + "\n")
    for row in rows:
        buf.write(",".join(str(v) for v in row) + "\n")
    return buf.getvalue()


@dataclass(frozen=True)
class VectorFile:
    """A parsed vector file: the image it names and its rows."""

    image_name: str
    image_crc32: int
    rows: tuple[tuple[int, ...], ...]

    @property
    def inputs(self) -> list[TickInput]:
        """The input columns as TickInput records."""
        return [TickInput(*r[1:len(INPUT_COLUMNS)]) for r in self.rows]


class VectorFormatError(ValueError):
    """A vector file does not follow the documented format."""


def read_vector(path: Path) -> VectorFile:
    """Parse a vector file; raises VectorFormatError with the line number on any deviation."""
    image_name, crc, header_seen = "", -1, False
    rows = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith("#"):
            parts = line[1:].split()
            if parts[:1] == ["image:"] and len(parts) >= 4:
                image_name, crc = parts[1], int(parts[3], 16)
            continue
        if not header_seen:
            if tuple(line.split(",")) != COLUMNS:
                raise VectorFormatError(f"{path}:{lineno}: column header does not match")
            header_seen = True
            continue
        try:
            row = tuple(int(v) for v in line.split(","))
        except ValueError:
            raise VectorFormatError(f"{path}:{lineno}: non-integer field") from None
        if len(row) != len(COLUMNS):
            raise VectorFormatError(f"{path}:{lineno}: {len(row)} fields, expected {len(COLUMNS)}")
        rows.append(row)
    if not image_name:
        raise VectorFormatError(f"{path}: no '# image: NAME crc32: 0x...' line")
    return VectorFile(image_name=image_name, image_crc32=crc, rows=tuple(rows))
