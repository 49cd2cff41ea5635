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
