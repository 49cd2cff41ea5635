"""protocol/uds.py: the controller coefficients' DIDs are wire numbers, written out."""

from __future__ import annotations

from dataclasses import fields

from protocol.image import DIRECTIONS, ControllerCoefficients, DirectionCoefficients
from protocol.uds import (
    PARAMETER_BY_DID,
    PARAMETER_DIDS,
    PARAMETER_NAMES,
    Did,
    coefficient_names,
    parameter_did,
)

WIRE = {
    "flags": 0xFE00, "lut_points": 0xFE01, "kp_q23": 0xFE02, "ki_t_q23": 0xFE03,
    "kd_t_q23": 0xFE04, "deriv_beta_q31": 0xFE05, "lambda1_q31": 0xFE06, "lambda2_q31": 0xFE07,
    "tau_g_t_q23": 0xFE08, "a_g_q31": 0xFE09, "omega_g_q31": 0xFE0A, "kpos_t_q31": 0xFE0B,
    "speed_limit_q31": 0xFE0C, "torque_limit_q31": 0xFE0D, "gq_beta_q31": 0xFE0E,
    "lambda_j_q16": 0xFE0F, "t_yh_min_q16": 0xFE10, "t_yh_max_q16": 0xFE11,
    **{f"{d}.{name}": base + k for d, base in (("cw", 0xFE12), ("ccw", 0xFE18))
       for k, name in enumerate(("f_max_q15", "f_k_q15", "m_v_q23", "lut_inv_step",
                                 "lut_inv_shift", "presliding_k_q23"))},
}
"""The numbers drives and hosts already speak (protocol/SPEC.md): a change here is a protocol
change, never a side effect of reordering a dataclass."""


def test_the_wire_numbers_are_the_published_ones() -> None:
    assert PARAMETER_DIDS == WIRE


def test_every_coefficient_has_one_number_and_no_number_two_names() -> None:
    assert sorted(PARAMETER_DIDS) == sorted(coefficient_names())
    assert len(set(PARAMETER_DIDS.values())) == len(PARAMETER_DIDS)
    assert all(0xFE00 <= did <= 0xFEFF for did in PARAMETER_DIDS.values())
    assert not set(PARAMETER_DIDS.values()) & {int(d) for d in Did if d != Did.PARAMETER_BASE}


def test_names_and_numbers_map_both_ways() -> None:
    for name in PARAMETER_NAMES:
        assert PARAMETER_BY_DID[parameter_did(name)] == name
    assert PARAMETER_NAMES == tuple(sorted(PARAMETER_DIDS, key=PARAMETER_DIDS.__getitem__))


def test_each_number_is_the_one_its_field_declares_not_its_position() -> None:
    for f in fields(ControllerCoefficients):
        assert isinstance(f.metadata["did"], int), f"{f.name} declares no DID"
        if f.name not in DIRECTIONS:
            assert PARAMETER_DIDS[f.name] == f.metadata["did"]
    offsets = [d.metadata["did"] for d in fields(DirectionCoefficients)]
    assert all(isinstance(k, int) for k in offsets)
    spans = sorted(f.metadata["did"] for f in fields(ControllerCoefficients)
                   if f.name in DIRECTIONS)
    assert max(offsets) < spans[1] - spans[0], "a direction's DIDs run into the next's"
