"""Conformance vectors: bit-exact replay, and regeneration reproduces the files."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_sim.controller import FcpidController
from firmware_sim.tick_fast import FastFcpidController
from firmware_sim.vectors import COLUMNS, VectorFormatError, read_vector, run_vector
from protocol.image import parse_image
from tools.gen_vectors import DEFAULT_OUT, write_vectors

VECTOR_FILES = sorted(DEFAULT_OUT.glob("*.csv"))


def test_vector_set_is_complete() -> None:
    names = {p.stem for p in VECTOR_FILES}
    for seq in ("step", "square", "ramp", "reversals", "saturation", "noise", "position",
                "modes", "extremes"):
        assert f"fcpid__{seq}" in names and f"pid__{seq}" in names


def _column(rows: tuple[tuple[int, ...], ...], name: str) -> list[int]:
    return [r[COLUMNS.index(name)] for r in rows]


def test_the_observer_vectors_exercise_the_observer() -> None:
    """Both observer images run start-up, square wave, reversals, saturation, a held load, the
    mode switch and a reset; between them the estimate is clamped at both signs, tracks a load
    inside its bound, and is large while the torque limit cuts the command; the extreme
    observer's model input leaves int32 (a port must hold it in 64 bits)."""
    names = {p.stem for p in VECTOR_FILES}
    for image in ("observer", "observer_zoh"):
        for seq in ("square", "reversals", "saturation", "load", "switch", "extremes"):
            assert f"{image}__{seq}" in names
    assert {"observer__step", "observer__modes", "observer__base"} <= names
    bound = {}
    for image in ("observer", "observer_zoh", "observer_extreme"):
        bound[image] = parse_image((DEFAULT_OUT / f"{image}.fcpimg").read_bytes()
                                   ).observer.bound_q31
    for image in ("observer", "observer_zoh"):
        vec = read_vector(DEFAULT_OUT / f"{image}__load.csv")
        obs, cmd = _column(vec.rows, "obs_q31"), _column(vec.rows, "cmd_q15")
        limit = max(abs(c) for c in cmd)
        # the torque limit cuts the command while the estimate holds the load's
        assert any(abs(c) == limit and abs(o) > bound[image] // 2
                   for c, o in zip(cmd, obs, strict=True))
        switch = read_vector(DEFAULT_OUT / f"{image}__switch.csv")
        modes, primed = _column(switch.rows, "mode"), _column(switch.rows, "state_primed")
        assert {1, 2} <= set(modes) and 0 in primed[1:]  # both modes, and a reset between
    square = _column(read_vector(DEFAULT_OUT / "observer__square.csv").rows, "obs_q31")
    assert {-bound["observer"], bound["observer"]} <= set(square)
    tracking = _column(read_vector(DEFAULT_OUT / "observer_zoh__load.csv").rows, "obs_q31")[100:]
    assert sum(0 < abs(o) < bound["observer_zoh"] for o in tracking) > 0.9 * len(tracking)
    extreme = read_vector(DEFAULT_OUT / "observer_extreme__extremes.csv").rows
    # the model input, the command less the feed-forward, saturates at the int32 range
    assert max(abs(u) for u in _column(extreme, "state_obs_u_prev_q31")) >= (1 << 31) - 1


@pytest.mark.parametrize("controller", [FcpidController, FastFcpidController],
                         ids=["reference", "fast"])
@pytest.mark.parametrize("path", VECTOR_FILES, ids=lambda p: p.stem)
def test_replay_is_bit_exact(path: Path, controller: type[FcpidController]) -> None:
    vec = read_vector(path)
    image = parse_image((path.parent / vec.image_name).read_bytes())
    assert image.crc32 == vec.image_crc32
    replayed = run_vector(image, vec.inputs, controller)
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
