"""``fcpid telemetry record --frames``: letters to the drive's TELEMETRY_FRAMES mask."""

from __future__ import annotations

import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from host.telemetry import FRAME_LETTERS, frames_mask
from protocol.frames import TELEMETRY_ALL, TELEMETRY_MASK_DEFAULT, TELEMETRY_TRACKING


def test_the_letters_name_the_frames_in_mask_order() -> None:
    assert FRAME_LETTERS == "ABCD"
    assert frames_mask("ABCD") == TELEMETRY_ALL
    assert frames_mask("AB") == TELEMETRY_TRACKING == TELEMETRY_MASK_DEFAULT
    assert (frames_mask("a"), frames_mask("b"), frames_mask("C"), frames_mask("d")) == (1, 2, 4, 8)


@given(st.text(alphabet="ABCDabcd", min_size=1, max_size=12))
def test_any_subset_in_any_order_and_case_is_its_bits(letters: str) -> None:
    expected = 0
    for letter in set(letters.upper()):
        expected |= 1 << "ABCD".index(letter)
    assert frames_mask(letters) == expected


@pytest.mark.parametrize("letters", ["", "E", "AB1", "A B", "ß"])
def test_other_letters_are_a_usage_error(letters: str) -> None:
    with pytest.raises(ValueError, match="telemetry frames are letters of ABCD"):
        frames_mask(letters)


def test_a_recording_counts_values_the_protocol_lacks_and_keeps_going(tmp_path) -> None:
    """A telemetry frame with a state no drive defines is recorded as it came and counted."""
    import threading
    import uuid

    import can

    from host.telemetry import record
    from protocol.frames import HEARTBEAT, TELEMETRY_A, TELEMETRY_D, Function, can_id

    channel = f"fcpid-record-{uuid.uuid4().hex}"
    done = threading.Event()

    def odd_drive() -> None:
        with can.Bus(interface="virtual", channel=channel) as bus:
            tick = 0
            while not done.is_set():
                frames = [(Function.TELEMETRY_A, TELEMETRY_A.encode(tick, 0, 0)),
                          (Function.TELEMETRY_D, TELEMETRY_D.encode(tick, 0, 77, 0, 0))]
                if tick % 10 == 0:
                    frames.append((Function.HEARTBEAT, HEARTBEAT.encode(1, 0, 0, 0, 1, 9)))
                for function, data in frames:
                    bus.send(can.Message(arbitration_id=can_id(function, 1), data=data,
                                         is_extended_id=False))
                tick = (tick + 1) & 0xFFFF
                time.sleep(0.001)

    sender = threading.Thread(target=odd_drive, daemon=True)
    with can.Bus(interface="virtual", channel=channel) as bus:
        sender.start()
        try:
            result = record(bus, 1, 50, tmp_path / "t.asc", wall_timeout_s=10.0)
        finally:
            done.set()
            sender.join(2)
    assert result["ticks"] == 50 and result["samples"] == 50
    assert result["unknown_values"]["TELEMETRY_D.state"] >= 50
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[1].split(",")[rows[0].split(",").index("state")] == "77"
