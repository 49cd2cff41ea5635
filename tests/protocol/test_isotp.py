"""The drive-side ISO-TP endpoint against itself and against malformed input."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.isotp import IsoTpEndpoint, stmin_ns


@settings(max_examples=150, deadline=None)
@given(st.binary(min_size=1, max_size=4095), st.integers(0, 16), st.sampled_from([0, 1, 0xF3]))
def test_any_payload_crosses_with_any_flow_control(payload: bytes, block: int,
                                                   stmin: int) -> None:
    """Our sender against a peer receiver that asks for ``block`` frames at a time."""
    wire: list[bytes] = []
    sender = IsoTpEndpoint(wire.append)
    receiver = IsoTpEndpoint(lambda _fc: None)  # its own flow control is replaced below
    got: list[bytes] = []
    now = 0
    sender.send(payload, now)
    since_fc = 0
    for _ in range(5000):
        while wire:
            frame = wire.pop(0)
            msg = receiver.on_frame(frame, now)
            if msg is not None:
                got.append(msg)
                continue
            if frame[0] >> 4 == 1:
                since_fc = 0
                sender.on_frame(bytes((0x30, block, stmin)), now)
            elif frame[0] >> 4 == 2:
                since_fc += 1
                if block and since_fc == block:  # a real receiver asks for the next block
                    since_fc = 0
                    sender.on_frame(bytes((0x30, block, stmin)), now)
        if got:
            break
        now += 1_000_000
        sender.poll(now)
    assert got == [payload]
    assert sender.errors == receiver.errors == 0 and not sender.busy


def test_malformed_frames_are_counted_not_raised() -> None:
    out: list[bytes] = []
    ep = IsoTpEndpoint(out.append)
    for frame in (b"", b"\x00", b"\x08" + bytes(8), b"\x10\x05" + bytes(6), b"\x21abc",
                  b"\x40\x00", b"\x30\x00\x00", b"\x10"):
        assert ep.on_frame(frame, 0) is None
    assert ep.errors == 8
    assert ep.on_frame(b"\x03\x22\xf1\x95", 0) == b"\x22\xf1\x95"


def test_wrong_sequence_aborts_and_timeout_expires() -> None:
    out: list[bytes] = []
    ep = IsoTpEndpoint(out.append)
    ep.on_frame(b"\x10\x10" + bytes(6), 0)
    assert out[-1][0] == 0x30
    assert ep.on_frame(b"\x22" + bytes(7), 0) is None and ep.errors == 1
    ep.on_frame(b"\x10\x10" + bytes(6), 0)
    ep.poll(2_000_000_000)
    assert ep.errors == 2
    assert ep.on_frame(b"\x21" + bytes(7), 0) is None and ep.errors == 3


def test_stmin_table() -> None:
    assert stmin_ns(0) == 0 and stmin_ns(5) == 5_000_000
    assert stmin_ns(0xF1) == 100_000 and stmin_ns(0xF9) == 900_000
    assert stmin_ns(0x80) == 127_000_000
