"""The C parser and tick under UndefinedBehaviorSanitizer, on hostile input, in a child process.

The child (``python -m firmware.fuzz``) aborts at the first undefined behaviour, and faults on
any read past either end of an image (guard pages); here every verdict is also compared with
the Python reference: the same refusal class for each damaged image, the same state after each
tick of a random image.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

from firmware import IMAGE_STATUS_CODES
from firmware_sim.controller import FcpidController
from host.image_builder import build_controller_image
from protocol.image import ControllerImage, FeatureFlag, parse_image
from protocol.scaling import INT32_MAX, INT64_MAX, INT64_MIN
from tests.firmware.imagefuzz import mutate, python_class
from tests.firmware.randomized import (
    extreme_observer,
    extreme_presliding_image,
    random_image,
    random_inputs,
)
from tests.keys import signed
from tools.gen_vectors import DEFAULT_OUT

ROOT = Path(__file__).resolve().parents[2]


def _parse_corpus(images: list[bytes], rng: random.Random) -> list[bytes]:
    corpus: list[bytes] = []
    for data in images:
        corpus += [data, data[:0], data[:35], data[:36], data[:39], data[:40]]
        corpus += [data[:rng.randrange(len(data))] for _ in range(40)]
        corpus += [mutate(data, rng) for _ in range(400)]
    corpus += [rng.randbytes(rng.randint(0, 300)) for _ in range(100)]
    return corpus


def _run_child(cases: list[dict]) -> list:
    proc = subprocess.run([sys.executable, "-m", "firmware.fuzz"], input=json.dumps(cases),
                          capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    if proc.returncode != 0:
        case = cases[len(results)] if len(results) < len(cases) else None
        pytest.fail(f"the sanitized C core died (exit {proc.returncode}) on case "
                    f"{len(results)}: {json.dumps(case)[:400]}\n{proc.stderr[-3000:]}")
    assert len(results) == len(cases)
    return results


@pytest.fixture(scope="module")
def vector_images() -> list[bytes]:
    """Every vector image, and the small ones signed too (the trailer checks)."""
    images = [(DEFAULT_OUT / f"{n}.fcpimg").read_bytes()
              for n in ("fcpid", "pid", "tight", "presliding", "presliding_tight", "observer",
                        "observer_zoh")]
    return [*images, signed(images[2]), signed(images[4]), signed(images[6])]


def test_parser_never_misbehaves_and_refuses_as_python(vector_images: list[bytes],
                                                       reference_params) -> None:
    big = build_controller_image(reference_params, lut_points=1025).to_bytes()
    corpus = _parse_corpus([*vector_images, big], random.Random(16))
    results = _run_child([{"parse": data.hex()} for data in corpus])
    seen = set()
    for data, (at_end, at_start, slot_end, slot_start) in zip(corpus, results, strict=True):
        expected = python_class(data)
        seen.add(expected)
        codes = (IMAGE_STATUS_CODES[at_end], IMAGE_STATUS_CODES[at_start])
        assert codes == (expected, expected), data.hex()[:200]
        assert slot_end == slot_start <= len(data)
    assert seen == set(IMAGE_STATUS_CODES)  # the corpus reaches every refusal class


def test_ticks_of_random_images_never_misbehave(fcpid_image: ControllerImage) -> None:
    rng = random.Random(14)
    presliding = int(FeatureFlag.FEEDFORWARD | FeatureFlag.PRESLIDING)
    observer = int(FeatureFlag.OBSERVER)
    images = [random_image(rng, fcpid_image, (presliding if n % 2 else 0)
                           | (observer if n % 4 < 2 else 0)) for n in range(16)]
    images += [extreme_presliding_image(fcpid_image, presliding | extra)
               for extra in (0, int(FeatureFlag.BASE_RELATIVE),
                             int(FeatureFlag.BASE_RELATIVE | FeatureFlag.BASE_DIRECT))]
    # the observer at its extremes, with the largest feed-forward of either sign against it:
    # every product of its model at 2**62, the model input at 65535 * 2**16
    images += [extreme_presliding_image(fcpid_image, presliding | observer | extra,
                                        extreme_observer(n))
               for n, extra in ((6, 0), (2, int(FeatureFlag.ANTI_WINDUP)))]
    runs = [random_inputs(rng, image, 150) for image in images]
    # the integrated angle starts anywhere, its int64 ends included (saturation, not overflow)
    thetas = [rng.choice((0, INT64_MAX - (1 << 33), INT64_MIN + (1 << 33),
                          rng.randint(INT64_MIN, INT64_MAX))) for _ in images]
    results = _run_child([{"tick": img.to_bytes().hex(), "theta": theta,
                           "inputs": [list(a) for a in inputs]}
                          for img, theta, inputs in zip(images, thetas, runs, strict=True)])
    widest_model_input = 0
    for image, theta, inputs, after in zip(images, thetas, runs, results, strict=True):
        py = FcpidController(parse_image(image.to_bytes()))
        py.theta = theta
        for args, c_fields in zip(inputs, after, strict=True):
            py.tick(*args)
            expected = {**py.telemetry(), **py.state()}
            assert {k: c_fields[k] for k in expected} == expected, args
            widest_model_input = max(widest_model_input, abs(py.obs_u_prev_q31))
    assert widest_model_input > INT32_MAX  # the observer's input beyond int32 was reached
