"""Engine choice: the C port runs in the co-simulation and in the drive node, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.cosim import CoSimulation
from firmware_sim.engines import (
    ENGINES,
    check_engine,
    default_engine,
    engine_selected,
    new_controller,
)
from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from host.image_builder import build_controller_image
from protocol import frames as fr
from protocol.frames import Controlword, Function
from protocol.image import ControllerImage, FeatureFlag
from protocol.modes import ControlMode


def _square(image: ControllerImage):
    amp = image.header.scalings.speed_to_q31(math.radians(0.2))
    speed = int(ControlMode.SPEED)
    return lambda n: (speed, amp if (n // 90) % 2 == 0 else -amp, 0)


@pytest.mark.parametrize("features", [FeatureFlag.fcpid(), FeatureFlag.fcpid_presliding(),
                                      FeatureFlag.fcpid_observer()],
                         ids=["fcpid", "presliding", "observer"])
@pytest.mark.parametrize("engine,ticks", [("c", 600), ("cortex-m4", 250)])
def test_cosimulation_trace_is_identical_on_every_engine(engine: str, ticks: int,
                                                         features: FeatureFlag,
                                                         reference_params) -> None:
    image = build_controller_image(reference_params.with_features(features))
    platform = reference_platform()  # the base moves: the base-rate input is exercised too
    runs = {e: CoSimulation(image, platform, engine=e).run(ticks, _square(image))
            for e in ("python", engine)}
    assert any(runs["python"]["ff_nm"])  # the feed-forward acted
    for name in runs["python"].columns:
        assert np.array_equal(runs["python"][name], runs[engine][name]), name


def _drive_frames(image: ControllerImage, engine: str,
                  ticks: int) -> list[tuple[int, bytes, int]]:
    """Every frame on the bus while a host enables drive 1 and runs a square wave."""
    net = Network(reference_platform(), {1: image}, engine=engine)
    frames: list[tuple[int, bytes, int]] = []
    net.taps.append(lambda f: frames.append((f.arbitration_id, bytes(f.data), f.timestamp_ns)))
    setpoint = fr.can_id(Function.SETPOINT, 1)
    for cw, _ in fr.ENABLE_SEQUENCE:
        net.inject(setpoint, fr.SETPOINT.encode(int(cw), int(ControlMode.SPEED), 0, 0))
        net.run(3)
    amp = round(math.radians(0.2) / fr.SPEED_LSB_RAD_S)
    for n in range(ticks):
        if n % 90 == 0:
            net.inject(setpoint, fr.SETPOINT.encode(int(Controlword.ENABLE_OPERATION),
                                                    int(ControlMode.SPEED), 0,
                                                    amp if n % 180 == 0 else -amp))
        net.step()
    assert net.drives[1].controller.cmd_q15 != 0
    return frames


def test_drive_node_sends_the_same_frames_on_the_c_engine(fcpid_image: ControllerImage) -> None:
    python = _drive_frames(fcpid_image, "python", 400)
    c = _drive_frames(fcpid_image, "c", 400)
    telemetry = fr.can_id(Function.TELEMETRY_A, 1)
    # the default telemetry runs at every TELEMETRY_DIVIDER_DEFAULT-th SYNC
    assert sum(1 for f in c if f[0] == telemetry) >= 400 // fr.TELEMETRY_DIVIDER_DEFAULT - 1
    assert c == python


def test_process_default_applies_where_no_engine_is_named(fcpid_image: ControllerImage) -> None:
    assert default_engine() in ENGINES
    with engine_selected("c"):
        assert type(new_controller(fcpid_image)).__name__ == "HostController"
        net = Network(reference_platform().with_base("none"), {1: fcpid_image})
        assert type(net.drives[1].controller).__name__ == "HostController"
        net.drives[1].reset()  # a reset keeps the engine the node was made with
        assert type(net.drives[1].controller).__name__ == "HostController"
    assert type(new_controller(fcpid_image, "python")).__name__ == "FastFcpidController"


def test_the_default_is_c_where_its_extra_is_installed_unless_the_environment_says(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from firmware_sim import engines

    monkeypatch.delenv("FCPID_ENGINE", raising=False)
    installed = engines.c_extra_installed()
    assert engines._initial_default() == (engines.AUTOMATIC if installed else "python")
    assert engines._resolved(engines.AUTOMATIC) == ("c" if installed else "python")
    monkeypatch.setattr(engines, "c_extra_installed", lambda: False)
    assert engines._initial_default() == "python"  # the README's first command, no extras
    monkeypatch.setenv("FCPID_ENGINE", "cortex-m4")
    assert engines._initial_default() == "cortex-m4"
    monkeypatch.setenv("FCPID_ENGINE", "fortran")
    with pytest.raises(ValueError, match="unknown engine 'fortran'"):
        engines._initial_default()


def test_an_installed_c_engine_that_does_not_build_leaves_the_default_on_python(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from firmware.build import BuildError
    from firmware_sim import engines

    def no_build() -> None:
        raise BuildError("building the host C engine failed: zig: not found")

    monkeypatch.setattr("firmware.host.library", no_build)
    monkeypatch.setattr(engines, "_automatic_choice", None)
    with pytest.warns(RuntimeWarning, match="does not build or load here.*zig: not found"):
        assert engines._resolved(engines.AUTOMATIC) == "python"
    assert engines._resolved(engines.AUTOMATIC) == "python"  # decided once


def test_unknown_engine_is_refused_with_the_choices() -> None:
    with pytest.raises(ValueError, match="choose one of python, c, cortex-m4"):
        check_engine("verilog")
    with pytest.raises(ValueError, match="unknown engine"), engine_selected("fortran"):
        pass


def test_a_missing_extra_is_named_before_any_work(monkeypatch, capsys) -> None:
    import firmware_sim.engines as engines
    from workbench.cli import EXIT_FAILED, main

    def no_cffi(name: str):
        raise ModuleNotFoundError("No module named 'cffi'", name="cffi")

    monkeypatch.setattr(engines.importlib, "import_module", no_cffi)
    with pytest.raises(engines.EngineUnavailableError, match=r"pip install -e '\.\[c\]'"):
        engines.new_controller(None, "c")  # type: ignore[arg-type]
    assert main(["sim", "--engine", "c", "--duration", "0.1"]) == EXIT_FAILED
    assert "the c engine needs the package cffi: pip install -e '.[c]'" in capsys.readouterr().err
