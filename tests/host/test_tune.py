"""``fcpid tune``: critical proportioning through a drive's services and telemetry."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import pytest

from host.params import REFERENCE_PARAMS, ControllerParams, load_params
from protocol.uds import Did
from tests.workbench import simproc
from workbench.cli import EXIT_USAGE, main

pytestmark = pytest.mark.both_drives  # every test here on the Python and the C drive


def test_tuning_over_the_bus_agrees_with_the_in_process_tuning(tmp_path: Path) -> None:
    """On the embedded emulator (the reference platform), within 10 % of the co-simulation's
    critical proportioning; the params file it writes is ready for image build."""
    doc_file, toml = tmp_path / "tune.json", tmp_path / "tuned.toml"
    assert main(["tune", "--steps", "6", "--json", str(doc_file), "-o", str(toml)]) == 0
    doc = json.loads(doc_file.read_text())
    assert doc["rig"] is True and doc["written"] is False and doc["trials"] > 8
    for key in ("kp", "ki", "kd", "kpos"):
        assert abs(doc["difference_from_in_process_pct"][key]) < 10.0, key
    tuned = load_params(toml)
    assert tuned.kp == pytest.approx(doc["kp"]) and tuned.ki == pytest.approx(doc["ki"])
    assert tuned.cw == load_params(REFERENCE_PARAMS).cw  # only the gains are tuned
    # and the observer's pair is the rule's for these gains, not the one the file came with
    from host.image_builder import quantized_header
    from host.observer_design import choose_observer_tuning

    rule = choose_observer_tuning(tuned, quantized_header(tuned).scalings)
    assert (tuned.observer.process_noise, tuned.observer.derivative_scale) \
        == (rule.process_noise, rule.derivative_scale)
    assert tuned.observer.derivative_scale != load_params(REFERENCE_PARAMS).observer\
        .derivative_scale


def test_tune_writes_its_gains_into_a_running_drive(tmp_path: Path,
                                                    reference_params: ControllerParams) -> None:
    """Against ``fcpid sim`` in another process, over socketcand: the drive runs the tuned
    gains afterwards, with its own feature flags."""
    from host.bus import open_bus
    from host.client import DriveClient
    from host.image_builder import build_controller_image

    doc_file = tmp_path / "tune.json"
    keys = tmp_path / "keys"
    assert main(["keys", "generate", str(keys)]) == 0
    with simproc.sim_process(tmp_path, "--provision", str(keys)) as (port, _proc, _stats):
        bus = simproc.bus_args(port)
        assert main(["tune", "--steps", "4", "--write", "--json", str(doc_file),
                     "--keys", str(keys), *bus]) == 0
        doc = json.loads(doc_file.read_text())
        tuned = build_controller_image(replace(reference_params, kp=doc["kp"], ki=doc["ki"],
                                               kd=doc["kd"], t_f=doc["t_f"],
                                               loop_bandwidth_hz=doc["loop_bandwidth_hz"],
                                               kpos=doc["kpos"])).coefficients
        args = argparse.Namespace(interface="socketcand", channel="can0", bitrate=None,
                                  bus_kwargs=bus[-2:])
        handle = open_bus(args)
        try:
            with DriveClient(handle, 1) as client:
                for name in ("kp_q23", "ki_t_q23", "kd_t_q23", "deriv_beta_q31", "gq_beta_q31",
                             "kpos_t_q31", "flags"):
                    assert client.read_parameter(name) == getattr(tuned, name), name
                assert client.read(Did.TELEMETRY_DIVIDER) == b"\x00\x04"  # as it was
        finally:
            handle.shutdown()
    assert doc["rig"] is True and "difference_from_in_process_pct" not in doc


def test_a_params_file_that_disagrees_with_the_drive_is_refused(tmp_path: Path,
                                                                capsys) -> None:
    other = tmp_path / "other.toml"  # the Table 1 file with another full-scale speed
    other.write_text(REFERENCE_PARAMS.read_text() + "\n[scaling]\nspeed_fs_rad_s = 8.0\n")
    keys = tmp_path / "keys"
    assert main(["keys", "generate", str(keys)]) == 0
    with simproc.sim_process(tmp_path, "--provision", str(keys)) as (port, _proc, _stats):
        assert main(["tune", "--params", str(other), "--keys", str(keys),
                     *simproc.bus_args(port)]) == EXIT_USAGE
    assert "give the params the drive's image was built from" in capsys.readouterr().err
