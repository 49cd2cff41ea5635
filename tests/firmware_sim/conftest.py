"""Fixtures shared by the firmware_sim tests."""

from __future__ import annotations

import pytest

from protocol.image import ControllerImage
from tests.firmware_sim.harness import Harness


@pytest.fixture()
def h(fcpid_image: ControllerImage) -> Harness:
    """A drive with the FCPID image on the simulated bus, a few periods after power-on."""
    harness = Harness(fcpid_image)
    harness.net.run(5)
    return harness
