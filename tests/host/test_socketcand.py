"""fcpid's socketcand client: the line codec (property tests), hostile input, the handshake,
and a server that goes away."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.simbus import SimFrame
from firmware_sim.socketcand_server import format_frame, parse_commands, parse_send
from host.socketcand import (
    MAX_LINE_CHARS,
    LineReader,
    SocketcandBus,
    SocketcandError,
    parse_frame_line,
    send_line,
)

standard_ids = st.integers(0, 0x7FF)
payloads = st.binary(max_size=8)


@given(standard_ids, payloads, st.integers(0, 2**40))
def test_a_frame_line_of_the_server_parses_to_the_same_frame(ident: int, data: bytes,
                                                             stamp_ns: int) -> None:
    line = format_frame(SimFrame(ident, data, timestamp_ns=stamp_ns)).decode()
    msg = parse_frame_line(line)
    assert msg is not None
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (ident, data, False)
    assert msg.timestamp == pytest.approx(stamp_ns / 1e9, abs=1e-6)


@given(standard_ids, payloads)
def test_a_send_line_is_what_the_server_reads(ident: int, data: bytes) -> None:
    commands, rest = parse_commands(send_line(can.Message(arbitration_id=ident, data=data,
                                                          is_extended_id=False)))
    assert rest == ""
    assert parse_send(commands[0]) == (ident, data)


def test_an_extended_frame_keeps_its_29_bits_both_ways() -> None:
    msg = parse_frame_line("< frame 1ABCDEF0 12.5 0102 >")
    assert msg is not None and msg.is_extended_id and msg.arbitration_id == 0x1ABCDEF0
    assert send_line(msg) == "< send 1ABCDEF0 2 01 02 >"


@pytest.mark.parametrize("line", [
    "< frame >", "< frame 123 >", "< frame 12 1.0 00 >", "< frame 800 1.0 00 >",
    "< frame 123 nan 00 >", "< frame 123 1.0 0 >", "< frame 123 1.0 001122334455667788 >",
    "< frame 123 1.0 zz >", "< frame 123 x 00 >", "< ok >", "< echo >", "< frame 123 1 2 3 >",
    "< frame -01 1.0 11 >", "< frame 0x1 1.0 11 >", "< frame 7_F 1.0 11 >",
    "< frame 123 1_0 11 >", "< frame 123 -5.0 11 >", "< frame 123 1e3 11 >",
    "< frame 123 inf 11 >", "< frame 123 1.0 +1 >",
])
def test_a_line_that_is_not_a_good_frame_is_none(line: str) -> None:
    assert parse_frame_line(line) is None


@given(st.text(max_size=200))
def test_no_text_makes_the_frame_parser_raise(text: str) -> None:
    parse_frame_line("<" + text + ">")


@given(st.lists(st.sampled_from(["< hi >", "< ok >", "< frame 123 1.000000 0102 >",
                                 "< frame 7FF 2.5  >", "< echo >"]), max_size=30),
       st.lists(st.integers(1, 40), min_size=1, max_size=40))
def test_lines_come_out_whole_however_the_stream_is_cut(lines: list[str],
                                                        cuts: list[int]) -> None:
    stream = "".join(lines).encode()
    reader, out, at, k = LineReader(), [], 0, 0
    while at < len(stream):
        size = cuts[k % len(cuts)]
        out += reader.feed(stream[at:at + size])
        at, k = at + size, k + 1
    assert out == lines
    assert reader.pending == "" and reader.dropped == 0


@given(st.binary(max_size=2000))
def test_garbage_is_bounded_and_the_next_line_still_reads(garbage: bytes) -> None:
    reader = LineReader()
    reader.feed(garbage)
    assert len(reader.pending) <= MAX_LINE_CHARS
    assert reader.feed(b"> < ok >")[-1:] == ["< ok >"]


def test_a_flood_of_openers_is_read_in_one_pass() -> None:
    """Thousands of "<" without a ">" (or with one far away) leave only what may still
    become a line, and the line after them reads."""
    reader = LineReader()
    assert reader.feed(b"<" * 60000) == []
    assert reader.pending == "<"
    assert reader.feed(b"<" * 60000 + b" ok >< ok >") == ["< ok >", "< ok >"]


def test_an_unterminated_line_is_dropped_at_the_next_one() -> None:
    reader = LineReader()
    assert reader.feed(b"< frame 123 1.0 01 < ok >") == ["< ok >"]
    assert reader.feed(b"<" + b"x" * (MAX_LINE_CHARS + 10)) == []
    assert reader.pending == ""
    assert reader.feed(b"< ok >") == ["< ok >"]


@contextmanager
def fake_server(script: list[bytes]) -> Iterator[tuple[int, list[bytes]]]:
    """A one-client server that sends ``script`` (one write per item, after each line it
    reads from the client past the first) and records what the client sent."""
    listener = socket.create_server(("127.0.0.1", 0))
    received: list[bytes] = []

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            conn.sendall(script[0])
            for item in script[1:]:
                chunk = conn.recv(4096)
                if not chunk:
                    return
                received.append(chunk)
                if item:
                    conn.sendall(item)
            conn.settimeout(2.0)
            try:
                while chunk := conn.recv(4096):
                    received.append(chunk)
            except OSError:
                pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1], received
    finally:
        listener.close()
        thread.join(5.0)


def test_frames_right_behind_the_last_ok_are_received() -> None:
    script = [b"< hi >", b"< ok >",
              b"< ok >< frame 101 1.000000 AA >< frame 102 1.000100 BBCC >< echo >"]
    with fake_server(script) as (port, _):
        bus = SocketcandBus("can0", "127.0.0.1", port)
        try:
            got = [bus.recv(1.0), bus.recv(1.0)]
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
                (0x101, b"\xaa"), (0x102, b"\xbb\xcc")]
            assert bus.recv(0.05) is None  # the echo is no frame
        finally:
            bus.shutdown()


def test_a_server_that_closes_in_the_handshake_is_a_handshake_error() -> None:
    with fake_server([b"< hi >", b""]) as (port, _):
        with pytest.raises(SocketcandError, match=r"handshake .* failed: the socketcand server "
                                                   r"closed the connection"):
            SocketcandBus("can0", "127.0.0.1", port)


def test_frames_before_the_rawmode_request_are_refused() -> None:
    with fake_server([b"< frame 101 1.000000 AA >< hi >"]) as (port, _):
        with pytest.raises(SocketcandError, match="expected '< hi >'"):
            SocketcandBus("can0", "127.0.0.1", port)


def test_a_refused_channel_is_a_clear_error() -> None:
    with fake_server([b"< hi >", b"< error could not open bus >"]) as (port, _):
        with pytest.raises(SocketcandError, match=r"expected '< ok >'.*could not open bus"):
            SocketcandBus("nope", "127.0.0.1", port)


def test_a_silent_server_is_a_timeout_not_a_hang() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    try:
        started = time.monotonic()
        with pytest.raises(SocketcandError, match="no '< hi >'"):
            SocketcandBus("can0", "127.0.0.1", listener.getsockname()[1],
                          connect_timeout_s=0.3)
        assert time.monotonic() - started < 5.0
    finally:
        listener.close()


def test_a_misspelt_option_is_refused() -> None:
    with pytest.raises(TypeError, match="'hots'"):
        SocketcandBus("can0", "127.0.0.1", 1, hots="x")


def test_a_closed_connection_raises_once_then_the_bus_is_silent() -> None:
    with fake_server([b"< hi >", b"< ok >", b"< ok >", b""]) as (port, received):
        bus = SocketcandBus("can0", "127.0.0.1", port)
        bus.send(can.Message(arbitration_id=0x601, data=b"\x01\x02", is_extended_id=False))
        time.sleep(0.1)
        assert b"< send 601 2 01 02 >" in b"".join(received)
    # the fake server has closed the connection
    with pytest.raises(can.CanOperationError, match="closed the connection"):
        bus.recv(1.0)
    started = time.monotonic()
    assert bus.recv(0.1) is None
    assert time.monotonic() - started >= 0.09  # it waits out the timeout, no busy spin
    with pytest.raises(can.CanOperationError, match="closed the connection"):
        bus.recv()  # no timeout: never a wait for ever on a dead connection
    with pytest.raises(can.CanOperationError, match="closed the connection"):
        bus.send(can.Message(arbitration_id=0x601, data=b"", is_extended_id=False))
    bus.shutdown()
