"""One declaration per parameter: every place a controller gain reaches is derived from its
declarations (docs/architecture.md, "Adding a controller gain"), and a gain missing from one
of them fails here."""

from __future__ import annotations

import tomllib
from dataclasses import fields, replace

import pytest

from host.coefficients import COEFFICIENTS, decode_coefficients, encode_coefficients, toml_key
from host.image_builder import build_controller_image
from host.params import (
    SCHEMA,
    ControllerParams,
    ObserverParams,
    params_from_mapping,
    params_to_toml,
)
from protocol.image import (
    ControllerCoefficients,
    ParamsStruct,
    non_negative_coefficients,
    parse_image,
)
from protocol.uds import PARAMETER_DIDS
from tools.gen_firmware_header import header_text

BUILT_BESIDE_THEIR_TABLES = ("flags", "lut_points", "cw", "ccw")
"""PARAMS fields that are not a parameter's conversion: the feature flags, the tables'
length, and the per-direction friction, built with the look-up tables."""


def test_every_scalar_coefficient_has_one_conversion_in_the_sections_order() -> None:
    scalar = [f.name for f in fields(ControllerCoefficients)
              if f.name not in BUILT_BESIDE_THEIR_TABLES]
    assert list(COEFFICIENTS) == scalar


def test_every_conversion_reads_a_declared_parameter() -> None:
    declared = {f.name for f in fields(ControllerParams) if "spec" in f.metadata}
    for name, c in COEFFICIENTS.items():
        assert c.param in declared, name
        section, _, key = toml_key(c.param).partition(".")
        assert key in SCHEMA[section], (name, section, key)


def test_every_coefficient_has_a_wire_number_and_the_struct_carries_it() -> None:
    subcons = {sc.name for sc in ParamsStruct.subcons if sc.name}
    for name in COEFFICIENTS:
        assert name in PARAMETER_DIDS, f"{name} has no DID"
        assert name in subcons
        assert f"int32_t {name};" in header_text()  # the C struct, regenerated from it


def test_the_non_negative_rule_reaches_python_and_c() -> None:
    names = non_negative_coefficients()
    assert "kp_q23" in names and "kd_t_q23" in names
    text = header_text()
    for name in names:
        assert f"X({name})" in text


def test_the_schema_is_the_fields_and_nothing_else() -> None:
    keyed = [(f.metadata["section"], f.metadata["key"] or f.name) for f in fields(ControllerParams)
             if "spec" in f.metadata]
    for section, key in keyed:
        assert key in SCHEMA[section]
    tables = {f.metadata["section"] for f in fields(ControllerParams) if "keys" in f.metadata}
    counted = len(keyed) + sum(len(SCHEMA[t]) for t in tables)
    assert counted == sum(len(keys) for keys in SCHEMA.values())
    assert list(SCHEMA["observer"]) == [f.name for f in fields(ObserverParams)]


def test_the_writer_and_the_reader_are_inverse(reference_params: ControllerParams) -> None:
    changed = replace(reference_params, kp=1.25, t_yh_max_s=0.3, hardware_id=7,
                      observer=replace(reference_params.observer, model="zoh",
                                       gyro_delay_samples=2))
    for params in (reference_params, changed):
        text = params_to_toml(params, "round trip")
        assert params_from_mapping(tomllib.loads(text)) == params


def test_every_coefficient_decodes_to_its_parameter(reference_params: ControllerParams) -> None:
    image = parse_image(build_controller_image(reference_params).to_bytes())
    s = image.header.scalings
    decoded = decode_coefficients(image.coefficients, s)
    raw = encode_coefficients(reference_params, s)
    for name, c in COEFFICIENTS.items():
        assert raw[name] == getattr(image.coefficients, name)
        want = getattr(reference_params, c.param)
        assert decoded[c.param] == pytest.approx(want, rel=1e-5, abs=1e-9), name


def test_an_unrepresentable_value_is_named_by_its_toml_key(
        reference_params: ControllerParams) -> None:
    from host.params import ParamsError

    with pytest.raises(ParamsError, match=r"pid\.kp"):
        build_controller_image(replace(reference_params, kp=1e9))
    with pytest.raises(ParamsError, match=r"position\.kpos"):
        build_controller_image(replace(reference_params, kpos=1e9))
