"""Params TOML: defaults, and errors that name the key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from host.params import (
    REFERENCE_PARAMS,
    ControllerParams,
    ParamsError,
    load_params,
    params_from_mapping,
)
from protocol.image import FeatureFlag


def _reference() -> dict:
    return tomllib.loads(REFERENCE_PARAMS.read_text())


def test_reference_file_loads_table1_and_defaults() -> None:
    p = load_params(REFERENCE_PARAMS)
    assert (p.cw.f_max, p.cw.f_k, p.cw.omega_s, p.cw.m_v) == (0.286, 0.107, 0.002, 0.025)
    assert (p.ccw.f_max, p.ccw.f_k, p.ccw.omega_s, p.ccw.m_v) == (0.359, 0.184, 0.003, 0.031)
    assert p.period_s == 0.001
    assert p.features == FeatureFlag.fcpid()


@pytest.mark.parametrize("section,key", [("friction.cw", "f_max"), ("friction.ccw", "m_v"),
                                         ("static_zone", "f_yh"), ("static_zone", "lambda_j")])
def test_missing_required_key_is_named(section: str, key: str) -> None:
    doc = _reference()
    table = doc["friction"][section.split(".")[1]] if "." in section else doc[section]
    del table[key]
    with pytest.raises(ParamsError, match=f"missing required key {section}.{key}"):
        params_from_mapping(doc)


def test_negative_value_is_named() -> None:
    doc = _reference()
    doc["friction"]["ccw"]["f_k"] = -0.184
    with pytest.raises(ParamsError, match=r"friction\.ccw\.f_k: -0.184 violates >= 0"):
        params_from_mapping(doc)


@pytest.mark.parametrize("mutate,match", [
    (lambda d: d["pid"].__setitem__("kq", 1.0), "unknown key pid.kq"),
    (lambda d: d.__setitem__("pidd", {}), r"unknown section \[pidd\]"),
    (lambda d: d["friction"].__setitem__("up", {}), r"unknown section \[friction.up\]"),
    (lambda d: d["static_zone"].__setitem__("f_yh", 0.4), "static_zone.f_yh"),
    (lambda d: d["pid"].__setitem__("lambda2", 0.001), "pid.lambda2"),
    (lambda d: d["friction"]["cw"].__setitem__("f_k", 0.5), "friction.cw.f_k"),
    (lambda d: d["friction"]["cw"].__setitem__("f_max", "big"), "friction.cw.f_max"),
    (lambda d: d.setdefault("limits", {}).__setitem__("torque_nm", 9.0), "limits.torque_nm"),
    (lambda d: d.setdefault("features", {}).__setitem__("feedforward", 1), "features.feedforward"),
    (lambda d: d.setdefault("presliding", {}).__setitem__("dahl_exponent", 5.0),
     "presliding.dahl_exponent"),
    (lambda d: d.setdefault("presliding", {}).__setitem__("stiffness_cw_nm_per_rad", 0.0),
     "presliding.stiffness_cw_nm_per_rad"),
])
def test_invalid_documents_name_the_key(mutate, match: str) -> None:
    doc = _reference()
    mutate(doc)
    with pytest.raises(ParamsError, match=match):
        params_from_mapping(doc)


def test_file_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ParamsError, match="no such file"):
        load_params(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[friction.cw\n")
    with pytest.raises(ParamsError, match="not valid TOML"):
        load_params(bad)


def test_features_can_be_switched_off_individually() -> None:
    doc = _reference()
    doc["features"] = {"static_zone": False, "accel_feedback": False}
    p = params_from_mapping(doc)
    off = FeatureFlag.STATIC_ZONE | FeatureFlag.ACCEL_FEEDBACK
    assert p.features == FeatureFlag.fcpid() & ~off


def test_the_presliding_preset_and_its_defaults() -> None:
    p = load_params(REFERENCE_PARAMS)
    assert (p.presliding_stiffness_cw, p.presliding_stiffness_ccw, p.dahl_exponent) == \
        (1500.0, 1500.0, 1.0)
    assert not p.features & (FeatureFlag.PRESLIDING | FeatureFlag.BASE_DIRECT)  # the paper's
    doc = _reference()
    doc["presliding"] = {"stiffness_cw_nm_per_rad": 900.0, "dahl_exponent": 0.5}
    doc["features"] = {"static_zone": False, "presliding": True}
    q = params_from_mapping(doc)
    assert (q.presliding_stiffness_cw, q.presliding_stiffness_ccw, q.dahl_exponent) == \
        (900.0, 1500.0, 0.5)
    assert q.features == (FeatureFlag.fcpid() & ~FeatureFlag.STATIC_ZONE) | FeatureFlag.PRESLIDING


def test_checked_params_holds_a_params_object_to_the_files_rules(
        reference_params: ControllerParams) -> None:
    """Params made in code (an identification's) pass the same checks as a file, without a
    round trip through TOML text."""
    from dataclasses import replace

    from host.params import checked_params

    assert checked_params(reference_params) == reference_params
    bad = replace(reference_params, cw=replace(reference_params.cw, f_k=1.0, f_max=0.5))
    with pytest.raises(ParamsError, match=r"friction\.cw\.f_k"):
        checked_params(bad)
    with pytest.raises(ParamsError, match=r"pid\.kp"):
        checked_params(replace(reference_params, kp=-1.0))
