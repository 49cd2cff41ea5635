"""The C drive's ISO-TP link (firmware/src/fcpid_isotp.c) against its reference model,
protocol/isotp.py: driven by the same frames, sends and clock, both send the same frames,
deliver the same messages and count the same errors, whatever the peer does (hypothesis)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware.isotp import CIsoTpEndpoint
from protocol.isotp import MAX_PAYLOAD, IsoTpEndpoint


class Pair:
    """The Python and the C link side by side, each with its own record of frames sent."""

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self.sent_python: list[bytes] = []
        self.sent_c: list[bytes] = []
        self.python = IsoTpEndpoint(self.sent_python.append, max_payload)
        self.c = CIsoTpEndpoint(self.sent_c.append, max_payload)

    def check(self) -> None:
        assert self.sent_c == self.sent_python
        assert self.c.errors == self.python.errors
        assert self.c.busy == self.python.busy


def _frame(kind: int, rest: bytes) -> bytes:
    return bytes([(kind << 4) | (rest[0] & 0x0F if rest else 0)]) + rest[1:]


FRAMES = st.builds(_frame, st.integers(0, 15), st.binary(max_size=8)) | st.binary(max_size=8)
ACTIONS = st.lists(st.one_of(
    st.tuples(st.just("frame"), FRAMES),
    st.tuples(st.just("send"), st.binary(max_size=300) | st.binary(min_size=4090, max_size=4100)),
    st.tuples(st.just("poll"), st.just(b"")),
), max_size=40)
STEPS = st.lists(st.sampled_from([0, 1, 50_000, 1_000_000, 999_999_999, 1_000_000_001]),
                 min_size=40, max_size=40)


@settings(max_examples=600, deadline=None)
@given(actions=ACTIONS, steps=STEPS, max_payload=st.sampled_from([MAX_PAYLOAD, 64, 8]))
def test_the_c_link_does_what_the_python_link_does(actions: list, steps: list[int],
                                                   max_payload: int) -> None:
    pair = Pair(max_payload)
    now = 0
    for (action, data), step in zip(actions, steps, strict=False):
        now += step
        if action == "frame":
            assert pair.c.on_frame(data, now) == pair.python.on_frame(data, now)
        elif action == "send":
            pair.c.send(data, now)
            pair.python.send(data, now)
        else:
            pair.c.poll(now)
            pair.python.poll(now)
        pair.check()


def _segments(message: bytes) -> list[bytes]:
    """A tester's frames for ``message`` (first frame, then consecutive frames)."""
    frames = [bytes([0x10 | len(message) >> 8, len(message) & 0xFF]) + message[:6]]
    for sn, at in enumerate(range(6, len(message), 7), start=1):
        frames.append(bytes([0x20 | sn & 0x0F]) + message[at:at + 7])
    return frames


def test_a_long_request_and_a_long_paced_response_go_through_both_alike() -> None:
    pair = Pair()
    request = bytes(range(256)) * 4 + b"end"
    delivered = []
    for i, frame in enumerate(_segments(request)):
        got_c, got_python = pair.c.on_frame(frame, i), pair.python.on_frame(frame, i)
        assert got_c == got_python
        delivered.append(got_c)
        pair.check()
    assert delivered[-1] == request and pair.sent_c == [b"\x30\x00\x00"]
    response = bytes(reversed(request))
    now = 10_000
    for link in (pair.c, pair.python):
        link.send(response, now)
    for fc, at in ((b"\x30\x04\xf5", 10_100), (b"\x31\x00\x00", 20_000),
                   (b"\x30\x00\x01", 30_000)):  # BS 4 with 500 us, a wait, then 1 ms
        for link in (pair.c, pair.python):
            link.on_frame(fc, at)
        pair.check()
        for t in range(at, at + 200_000_000, 250_000):
            pair.c.poll(t)
            pair.python.poll(t)
        pair.check()
    assert len(pair.sent_c) > 100 and not pair.c.busy


def test_the_boundaries_of_a_first_frame_and_of_a_single_frame_agree() -> None:
    for max_payload in (MAX_PAYLOAD, 64):
        for total in (0, 1, 6, 7, 8, 9, 63, 64, 65, 4094, 4095):
            for cut in (8, 7, 3):  # a whole frame, and short ones
                pair = Pair(max_payload)
                frame = (bytes([0x10 | total >> 8, total & 0xFF]) + bytes(range(1, 7)))[:cut]
                assert pair.c.on_frame(frame, 0) == pair.python.on_frame(frame, 0)
                pair.check()
        for size in range(0, 9):
            for length in range(1, 9):
                pair = Pair(max_payload)
                frame = (bytes([size]) + bytes(range(10, 17)))[:length]
                assert pair.c.on_frame(frame, 0) == pair.python.on_frame(frame, 0)
                pair.check()
