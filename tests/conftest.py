"""Shared fixtures: the reference parameters and images built from them."""

from __future__ import annotations

import pytest

from host.image_builder import build_controller_image
from host.params import REFERENCE_PARAMS, ControllerParams, load_params
from protocol.image import ControllerImage, FeatureFlag


@pytest.fixture(scope="session")
def reference_params() -> ControllerParams:
    return load_params(REFERENCE_PARAMS)


@pytest.fixture(scope="session")
def fcpid_image(reference_params: ControllerParams) -> ControllerImage:
    return build_controller_image(reference_params.with_features(FeatureFlag.fcpid()))


@pytest.fixture(scope="session")
def pid_image(reference_params: ControllerParams) -> ControllerImage:
    return build_controller_image(reference_params.with_features(FeatureFlag.pid_baseline()))


DRIVE_FIRMWARES = ("python", "c")
"""The drive firmwares a ``both_drives`` test runs against (``fcpid sim --drive``)."""


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """A test marked ``both_drives`` runs on each drive firmware, as ``[python]`` and ``[c]``."""
    if metafunc.definition.get_closest_marker("both_drives"):
        metafunc.parametrize("drive_firmware", DRIVE_FIRMWARES, indirect=True)


@pytest.fixture(autouse=True)
def drive_firmware(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """The drive firmware of a ``both_drives`` test, for every drive the test starts: in this
    process (the embedded emulator, build_network) and in the ``fcpid sim`` it spawns (the
    environment is inherited). Other tests get the process's default."""
    drive = getattr(request, "param", None)
    if drive is not None:
        monkeypatch.setenv("FCPID_DRIVE", drive)
    return drive
