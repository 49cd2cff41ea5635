"""Conformance vectors: bit-exact replay, and regeneration reproduces the files."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_sim.vectors import COLUMNS, VectorFormatError, read_vector, run_vector
from protocol.image import parse_image
from tools.gen_vectors import DEFAULT_OUT, write_vectors

VECTOR_FILES = sorted(DEFAULT_OUT.glob("*.csv"))


def test_vector_set_is_complete() -> None:
    names = {p.stem for p in VECTOR_FILES}
    for seq in ("step", "square", "ramp", "reversals", "saturation", "noise", "position",
                "modes", "extremes"):
        assert f"fcpid__{seq}" in names and f"pid__{seq}" in names


@pytest.mark.parametrize("path", VECTOR_FILES, ids=lambda p: p.stem)
def test_replay_is_bit_exact(path: Path) -> None:
    vec = read_vector(path)
    image = parse_image((path.parent / vec.image_name).read_bytes())
    assert image.crc32 == vec.image_crc32
    replayed = run_vector(image, vec.inputs)
    for expected, got in zip(vec.rows, replayed, strict=True):
        assert got == expected, f"{path.name} tick {expected[0]}: " + ", ".join(
            f"{c}: {e} != {g}" for c, e, g in zip(COLUMNS, expected, got, strict=True) if e != g)


def test_regeneration_reproduces_identical_files(tmp_path: Path) -> None:
    written = write_vectors(tmp_path)
    assert {p.name for p in written} == {p.name for p in DEFAULT_OUT.iterdir()
                                         if p.suffix in (".csv", ".fcpimg")}
    for p in written:
        assert p.read_bytes() == (DEFAULT_OUT / p.name).read_bytes(), p.name


def test_malformed_vector_file_is_reported_with_its_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    good = VECTOR_FILES[0].read_text().splitlines()
    bad.write_text("\n".join([*good[:5], "1,2,3"]) + "\n")
    with pytest.raises(VectorFormatError, match=r"bad.csv:6: 3 fields"):
        read_vector(bad)
