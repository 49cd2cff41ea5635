"""Cyclic frames: the struct hot path equals the construct definition; the DBC agrees."""

from __future__ import annotations

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from host.dbc import dbc_text
from protocol import frames as fr
from protocol.modes import ControlMode

DB = cantools.database.load_string(dbc_text([1, 5, 127]), "dbc")


def values_for(spec: fr.FrameSpec) -> st.SearchStrategy[tuple[int, ...]]:
    return st.tuples(*(st.integers(*f.raw_range) for f in spec.fields))


@pytest.mark.parametrize("spec", fr.CYCLIC_FRAMES, ids=lambda s: s.name)
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_round_trip_and_definition_agree(spec: fr.FrameSpec, data: st.DataObject) -> None:
    values = data.draw(values_for(spec))
    payload = spec.encode(*values)
    assert len(payload) == spec.length <= 8
    assert spec.decode(payload) == values == spec.unpack(payload)
    assert spec.build(dict(zip(spec.names, values, strict=True))) == payload
    assert tuple(spec.parse(payload).values()) == values


@pytest.mark.parametrize("spec", fr.CYCLIC_FRAMES, ids=lambda s: s.name)
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_dbc_decodes_like_our_decoder(spec: fr.FrameSpec, data: st.DataObject) -> None:
    values = data.draw(values_for(spec))
    payload = spec.encode(*values)
    node = data.draw(st.sampled_from([1, 5, 127]))
    ident = fr.SYNC_ID if spec is fr.SYNC else fr.can_id(spec.function, node)
    decoded = DB.decode_message(ident, payload, decode_choices=False)
    ours = spec.physical(payload)
    assert decoded.keys() == ours.keys()
    for name, value in ours.items():
        assert decoded[name] == pytest.approx(value, rel=1e-12, abs=1e-15)


def test_wrong_length_is_refused() -> None:
    with pytest.raises(fr.FrameError, match="expected 8"):
        fr.SENSOR.decode(b"\x00" * 7)


def test_identifiers() -> None:
    assert fr.can_id(fr.Function.SENSOR, 1) == 0x181
    assert fr.frame_for_id(0x181) == (fr.SENSOR, 1)
    assert fr.frame_for_id(0x080) == (fr.SYNC, 0)
    assert fr.frame_for_id(0x0A3) == (fr.EMERGENCY, 0x23)
    assert fr.frame_for_id(0x601) is None  # services are not cyclic frames
    assert fr.frame_for_id(0x100) is None
    for bad in (0, 128):
        with pytest.raises(ValueError):
            fr.can_id(fr.Function.SENSOR, bad)
    ids = [int(s.function) for s in fr.CYCLIC_FRAMES if s.function is not None]
    services = {fr.Function.SERVICE_REQUEST, fr.Function.SERVICE_RESPONSE}
    assert set(ids) == {int(f) for f in fr.Function} - services and len(ids) == len(set(ids))


@given(st.integers(1, 64), st.integers(0, 65535 - 64), st.integers(1, 127))
def test_a_node_sends_telemetry_once_in_every_divider_syncs(divider: int, start: int,
                                                            node: int) -> None:
    due = [t for t in range(start, start + divider) if fr.telemetry_due(t, node, divider)]
    assert len(due) == 1 and (due[0] - fr.telemetry_phase(node, divider)) % divider == 0


@given(st.integers(4, 64), st.integers(0, 65535))
def test_the_axes_of_a_platform_never_share_a_telemetry_period(divider: int, sync: int) -> None:
    assert sum(fr.telemetry_due(sync, node, divider) for node in (1, 2, 3)) <= 1
    assert not fr.telemetry_due(sync, 1, 0)  # divider 0: off


def test_heartbeats_take_periods_the_default_telemetry_leaves_free() -> None:
    phases = [fr.heartbeat_phase(node, 100) for node in (1, 2, 3)]
    assert len(set(phases)) == 3
    for phase in phases:
        assert not any(fr.telemetry_due(phase, node, fr.TELEMETRY_DIVIDER_DEFAULT)
                       for node in (1, 2, 3))


def test_enumerated_fields_name_their_enumeration() -> None:
    named = {(spec.name, f.name): f.values for spec in fr.CYCLIC_FRAMES for f in spec.fields
             if f.values is not None}
    assert named == {("SETPOINT", "mode"): ControlMode,
                     ("TELEMETRY_D", "state"): fr.DriveState,
                     ("HEARTBEAT", "state"): fr.DriveState,
                     ("HEARTBEAT", "mode"): ControlMode,
                     ("HEARTBEAT", "sequencer"): fr.SequencerState,
                     ("EMERGENCY", "error_code"): fr.FaultCode}


def test_values_an_enumeration_lacks_are_named_not_raised() -> None:
    good = fr.HEARTBEAT.physical(fr.HEARTBEAT.encode(1, 1, 0, 0, 4, 3))
    odd = fr.HEARTBEAT.physical(fr.HEARTBEAT.encode(99, 1, 200, 0, 4, 3))
    assert fr.HEARTBEAT.unknown_values(good) == ()
    assert fr.HEARTBEAT.unknown_values(odd) == ("state", "sequencer")
    assert fr.member_name(fr.DriveState, good["state"]) == "SWITCH_ON_DISABLED"
    assert fr.member_name(fr.DriveState, odd["state"]) == "unknown 99"
    assert not fr.is_member(fr.DriveState, 1.5)
