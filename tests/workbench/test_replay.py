"""``fcpid image replay``: the same vector file from every engine, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_sim.controller import FcpidController
from firmware_sim.vectors import COLUMNS
from protocol.image import parse_image
from tests.keys import signed
from tools.gen_vectors import DEFAULT_OUT
from workbench.cli import EXIT_IMAGE_REFUSED, EXIT_USAGE, main

IMAGE = DEFAULT_OUT / "tight.fcpimg"


def _replay(tmp_path: Path, engine: str, inputs: Path, *extra: str,
            image: Path = IMAGE) -> Path:
    out = tmp_path / f"out-{engine}.csv"
    assert main(["image", "replay", str(image), "--inputs", str(inputs), "--engine", engine,
                 "-o", str(out), *extra]) == 0
    return out


def test_three_engines_write_byte_identical_vector_files(tmp_path: Path) -> None:
    vector = DEFAULT_OUT / "tight__reversals.csv"
    report = tmp_path / "m4.json"
    outs = {e: _replay(tmp_path, e, vector, *(["--json", str(report)] if e == "cortex-m4"
                                            else [])).read_bytes()
            for e in ("python", "c", "cortex-m4")}
    assert outs["python"] == outs["c"] == outs["cortex-m4"]
    # a vector file as input: every tick reproduced, only the sequence comment differs
    assert outs["c"].splitlines()[2:] == vector.read_bytes().splitlines()[2:]
    doc = json.loads(report.read_text())
    assert doc["engine"] == "cortex-m4" and doc["ticks"] == 960
    ipt = doc["instructions_per_tick"]
    assert 0 < ipt["mean"] <= ipt["max"] <= 3000
    assert doc["ram_bytes"] == doc["data_bytes"] + doc["bss_bytes"] + doc["stack_bytes"]
    assert doc["text_bytes"] > 1000


def test_a_signed_presliding_image_replays_identically_on_every_engine(tmp_path: Path) -> None:
    """The base sequence (base_rate_q31 input, BASE_DIRECT, PRESLIDING state) from a signed
    image file: each engine's parser takes the trailer, and every row is the vector's."""
    image = tmp_path / "signed.fcpimg"
    image.write_bytes(signed((DEFAULT_OUT / "presliding.fcpimg").read_bytes()))
    vector = DEFAULT_OUT / "presliding__base.csv"
    outs = {e: _replay(tmp_path, e, vector, image=image).read_bytes()
            for e in ("python", "c", "cortex-m4")}
    assert outs["python"] == outs["c"] == outs["cortex-m4"]
    assert outs["c"].splitlines()[2:] == vector.read_bytes().splitlines()[2:]


def test_base_rate_column_reaches_the_tick(tmp_path: Path) -> None:
    image = parse_image(IMAGE.read_bytes())
    ref = image.header.scalings.speed_to_q31(0.01)
    rows = [(n, ref // 2, 1, ref, 0, (n % 7 - 3) * ref // 4) for n in range(200)]
    inputs = tmp_path / "in.csv"
    inputs.write_text("# base rate moving\nbase_rate_q31,tick,gyro_q31,mode,ref,pos_ref\n"
                      + "".join(f"{b},{n},{g},{m},{r},{p}\n" for n, g, m, r, p, b in rows))
    outs = {e: _replay(tmp_path, e, inputs).read_text() for e in ("python", "c")}
    assert outs["python"] == outs["c"]
    py, without = FcpidController(image), FcpidController(image)
    for _n, g, m, r, p, b in rows:
        py.tick(g, m, r, p, b)
        without.tick(g, m, r, p)
    last = outs["c"].splitlines()[-1].split(",")
    assert int(last[COLUMNS.index("r_est_q31")]) == py.r_est_q31 != without.r_est_q31
    assert int(last[COLUMNS.index("base_rate_q31")]) == rows[-1][5]  # r_est follows r - w_b


@pytest.mark.parametrize("content,message", [
    ("tick,gyro_q31,mode,ref\n0,1,1,1\n", "no column pos_ref"),
    ("tick,gyro_q31,mode,ref,pos_ref\n0,1,1,x,0\n", ":2: a field is not a decimal integer"),
    ("tick,gyro_q31,mode,ref,pos_ref\n0,1,1,1\n", ":2: 4 fields, the header has 5"),
    ("tick,gyro_q31,mode,ref,pos_ref\n0,2147483648,1,1,0\n", "gyro_q31 2147483648 does not fit"),
    ("tick,gyro_q31,mode,ref,pos_ref\n0,0,1,1,0\n2,0,1,1,0\n", ":3: tick is 2, expected 1"),
    ("# only a comment\n", "no ticks"),
])
def test_bad_input_files_are_one_line_errors(tmp_path: Path, capsys, content: str,
                                              message: str) -> None:
    inputs = tmp_path / "in.csv"
    inputs.write_text(content)
    assert main(["image", "replay", str(IMAGE), "--inputs", str(inputs)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "error" in err and message in err and "Traceback" not in err


def test_missing_files_and_damaged_images(tmp_path: Path, capsys) -> None:
    vector = DEFAULT_OUT / "tight__square.csv"
    assert main(["image", "replay", str(IMAGE), "--inputs", str(tmp_path / "no.csv")]) \
        == EXIT_USAGE
    assert "no such file" in capsys.readouterr().err
    damaged = tmp_path / "bad.fcpimg"
    damaged.write_bytes(IMAGE.read_bytes()[:-1] + b"\x00")
    assert main(["image", "replay", str(damaged), "--inputs", str(vector), "--engine", "c"]) \
        == EXIT_IMAGE_REFUSED
    assert "image refused (crc)" in capsys.readouterr().err
