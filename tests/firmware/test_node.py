"""The C drive node (firmware/src/fcpid_node.c) against its reference model, the Python
drive node (firmware_sim/drive/node.py): fed the same frames at the same times — SYNC and
sensor frames every period, setpoints through the CiA 402 states, a tester's services (an
unlock, settings, a sequence, reads, a parameter write), lost sensor frames and a lost SYNC,
garbage — the two send the same frames, byte for byte, at the same delays, and leave the same
flash."""

from __future__ import annotations

import math
import random
from dataclasses import replace

import pytest

from firmware.node import CDriveNode
from firmware_sim.drive.config import DriveConfig
from firmware_sim.drive.node import DriveNode
from firmware_sim.flash import Flash
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol import frames as fr
from protocol import uds
from protocol.frames import DriveState
from protocol.image import ControllerImage, FeatureFlag
from tests.keys import ACCESS_SECRET, PROVISIONING

NODE = 1
PERIOD = 1_000_000
FRAMES = 100_000
SEGMENTS = [uds.SegmentSpec(1, 30, 1 << 24, -(1 << 24)), uds.SegmentSpec(2, 20, 1 << 22),
            uds.SegmentSpec(1, 15, 0, 0, uds.SegmentFlag.STOP_ON_MOTION)]


class Pair:
    """A Python and a C node on copies of one flash (or both without one), each recording
    what it sends."""

    def __init__(self, image: ControllerImage, config: DriveConfig,
                 with_flash: bool = True) -> None:
        self.sent_python: list[tuple[int, bytes, int]] = []
        self.sent_c: list[tuple[int, bytes, int]] = []
        self.node = config.node_id
        self.flash_python = Flash(None) if with_flash else None
        self.flash_c = Flash(None) if with_flash else None
        self.python = DriveNode(image, replace(config, random_bytes=random.Random(3).randbytes),
                                lambda i, d, t: self.sent_python.append((i, bytes(d), t)),
                                flash=self.flash_python)
        self.c = CDriveNode(image, replace(config, random_bytes=random.Random(3).randbytes),
                            lambda i, d, t: self.sent_c.append((i, bytes(d), t)), self.flash_c)
        self.check()

    def frame(self, identifier: int, data: bytes, now: int) -> list[tuple[int, bytes, int]]:
        start = len(self.sent_python)
        self.python.on_frame(identifier, data, now)
        self.c.on_frame(identifier, data, now)
        self.check()
        return self.sent_python[start:]

    def poll(self, now: int) -> None:
        self.python.poll(now)
        self.c.poll(now)
        self.check()

    def check(self) -> None:
        assert self.sent_c == self.sent_python, _first_difference(self.sent_python, self.sent_c)
        if self.flash_c is not None:
            assert bytes(self.flash_c.data) == bytes(self.flash_python.data)
        assert self.c.state == self.python.state
        assert self.c.counters == self.python.counters


def _first_difference(expected: list, got: list) -> str:
    for i, (e, g) in enumerate(zip(expected, got, strict=False)):
        if e != g:
            return (f"frame {i}: python {e[0]:#x} {e[1].hex()} {e[2]}, "
                    f"c {g[0]:#x} {g[1].hex()} {g[2]}")
    return f"python sent {len(expected)} frames, c {len(got)}"


class ServiceTester:
    """Requests to the node through ISO-TP (single frames, or segmented after flow control)."""

    def __init__(self, pair: Pair) -> None:
        self.pair = pair
        self.request_id = fr.can_id(fr.Function.SERVICE_REQUEST, pair.node)
        self.response_id = fr.can_id(fr.Function.SERVICE_RESPONSE, pair.node)

    def request(self, message: bytes, now: int) -> bytes:
        pair = self.pair
        if len(message) <= 7:
            sent = pair.frame(self.request_id, bytes((len(message),)) + message, now)
        else:
            sent = pair.frame(self.request_id, bytes((0x10 | len(message) >> 8,
                                                      len(message) & 0xFF)) + message[:6], now)
            for sn, at in enumerate(range(6, len(message), 7), start=1):
                sent = pair.frame(self.request_id, bytes((0x20 | sn & 0x0F,)) + message[at:at + 7],
                                  now)
        responses = [d for i, d, _ in sent if i == self.response_id]
        if not responses:
            return b""
        first = responses[-1]
        if first[0] >> 4 == 0:
            return first[1:1 + (first[0] & 0x0F)]
        length = (first[0] & 0x0F) << 8 | first[1]
        rest = pair.frame(self.request_id, b"\x30\x00\x00", now)
        payload = first[2:] + b"".join(d[1:] for i, d, _ in rest if i == self.response_id)
        return payload[:length]


def _setpoint(controlword: int, mode: int, value: int) -> bytes:
    return fr.SETPOINT.encode(controlword, mode, 0, value)


def run_scenario(pair: Pair, rng: random.Random, periods: int) -> None:
    """A drive's working life in ``periods`` control periods, the events at fixed periods."""
    tester = ServiceTester(pair)
    node = pair.node
    sensor_id, setpoint_id = (fr.can_id(fr.Function.SENSOR, node),
                              fr.can_id(fr.Function.SETPOINT, node))
    seed = b""
    events = {
        5: lambda t: pair.frame(setpoint_id, _setpoint(0x06, 1, 0), t),
        7: lambda t: pair.frame(setpoint_id, _setpoint(0x07, 1, 0), t),
        9: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 1, 20_000_000), t),
        40: lambda t: tester.request(b"\x10\x03", t),
        41: lambda t: tester.request(b"\x27\x01", t),
        60: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 2, 3_000_000), t),
        80: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 3, 150_000), t),
        90: lambda t: tester.request(b"\x2e\xfd\x21\x00\x02", t),   # telemetry every 2nd SYNC
        91: lambda t: tester.request(b"\x2e\xfd\x23\x0f", t),       # all four frames
        100: lambda t: tester.request(b"\x31\x01\x02\x00" + uds.encode_segments(SEGMENTS), t),
        # refused starts while it runs leave it as it is: a start tick already past, and a
        # bad segment after a good one
        104: lambda t: tester.request(b"\x31\x01\x02\x02" + ((pair.python.sync_tick - 3)
                                                               & 0xFFFF).to_bytes(2, "big")
                                      + uds.encode_segments([uds.SegmentSpec(3, 9, 5)]), t),
        106: lambda t: tester.request(b"\x31\x01\x02\x00" + uds.encode_segments(
            [uds.SegmentSpec(3, 9, 5)]) + bytes(14), t),
        125: lambda t: tester.request(b"\x31\x03\x02\x00", t),
        170: lambda t: tester.request(b"\x22\xfd\x11\xfd\x12\xfd\x04\xfe\x02", t),
        180: lambda t: pair.frame(setpoint_id, _setpoint(0x06, 1, 0), t),
        182: lambda t: tester.request(b"\x2e\xfe\x02" + (9 << 23).to_bytes(4, "big"), t),
        184: lambda t: tester.request(b"\x22\xfd\x02\xfe\x02", t),
        186: lambda t: pair.frame(setpoint_id, _setpoint(0x07, 2, 0), t),
        188: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 2, -5_000_000), t),
        200: lambda t: tester.request(b"\x31\x01\x02\x02" + ((pair.python.sync_tick + 30)
                                                               & 0xFFFF).to_bytes(2, "big")
                                      + uds.encode_segments([uds.SegmentSpec(1, 25, 1 << 23)]),
                                      t),
        260: lambda t: pair.frame(0x123, b"\x01\x02", t),
        261: lambda t: pair.frame(setpoint_id, b"\x0f\x00", t),      # a short setpoint
        262: lambda t: pair.frame(fr.can_id(fr.Function.HEARTBEAT, node), b"\x00" * 7, t),
        263: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 9, 0), t),   # unknown mode
        264: lambda t: tester.request(b"\x10\x02", t),               # refused: enabled
        280: lambda t: pair.frame(setpoint_id, _setpoint(0x00, 0, 0), t),
        281: lambda t: tester.request(b"\x10\x02", t),
        282: lambda t: pair.frame(setpoint_id, _setpoint(0x0F, 1, 0), t),  # no power stage
        290: lambda t: tester.request(b"\x10\x01", t),
    }
    skip_sensor = set(range(300, 315))   # the sensor frames stop: a sensor timeout fault
    for k in range(periods):
        t = k * PERIOD
        if 330 <= k < 345:               # SYNC stops: the watchdog faults by poll
            pair.poll(t + 500_000)
            continue
        if k == 320:
            pair.frame(setpoint_id, _setpoint(0x80, 0, 0), t)  # fault reset
        sent = pair.frame(fr.SYNC_ID, fr.SYNC.encode(k & 0xFFFF), t)
        del sent
        if k not in skip_sensor:
            gyro = round(2e6 * math.sin(k / 9.0)) + rng.randrange(-500, 500)
            status = 0x03 if k % 50 else 0x01
            pair.frame(sensor_id, fr.SENSOR.encode(gyro, (k * 37) & 0xFFFF, k & 0xFF, status),
                       t + 100_000)
        if k in events:
            answer = events[k](t + 200_000)
            if k == 41 and isinstance(answer, bytes) and answer[:2] == b"\x67\x01":
                seed = answer[2:]
                tester.request(b"\x27\x02" + uds.security_key(seed, ACCESS_SECRET), t + 250_000)
        pair.poll(t + 500_000)
    assert seed, "the scenario unlocked the drive"


def _image(params: ControllerParams, features: FeatureFlag, axis: int = NODE
           ) -> ControllerImage:
    built = build_controller_image(params.with_features(features))
    return replace(built, header=replace(built.header, axis_id=axis), _encoded=b"")


@pytest.fixture(scope="module")
def images(reference_params: ControllerParams) -> dict[str, ControllerImage]:
    return {"fcpid": _image(reference_params, FeatureFlag.fcpid()),
            "pid": _image(reference_params, FeatureFlag.pid_baseline()),
            "observer": _image(reference_params, FeatureFlag.fcpid_observer()),
            "node 3": _image(reference_params, FeatureFlag.fcpid(), axis=3)}


@pytest.mark.parametrize(("name", "node", "with_flash"), [
    ("fcpid", NODE, True), ("pid", NODE, True), ("observer", NODE, True),
    ("node 3", 3, True), ("fcpid", NODE, False)],
    ids=["fcpid", "pid", "observer", "node-3", "without-flash"])
def test_the_c_node_sends_what_the_python_node_sends(images: dict, name: str, node: int,
                                                     with_flash: bool) -> None:
    config = DriveConfig(node_id=node, provisioning=PROVISIONING,
                         encoder_counts_per_rev=1 << 20, confirm_ticks=150)
    pair = Pair(images[name], config, with_flash)
    run_scenario(pair, random.Random(5), 360)
    kinds = {i for i, _, _ in pair.sent_python}
    assert {fr.can_id(f, node) for f in (fr.Function.ACTUATOR, fr.Function.TELEMETRY_A,
                                         fr.Function.TELEMETRY_D, fr.Function.HEARTBEAT,
                                         fr.Function.EMERGENCY,
                                         fr.Function.SERVICE_RESPONSE)} <= kinds


def test_a_node_gives_its_board_back_once(images: dict) -> None:
    config = DriveConfig(node_id=NODE, encoder_counts_per_rev=1 << 20)
    first = CDriveNode(images["fcpid"], config, lambda *_: None, Flash(None))
    board = first.board
    first.close()
    second = CDriveNode(images["fcpid"], config, lambda *_: None, Flash(None))
    assert second.board == board
    del first  # its finaliser ran at close(): the board stays the second node's
    import gc

    gc.collect()
    third = CDriveNode(images["fcpid"], config, lambda *_: None, Flash(None))
    assert third.board != second.board


def test_an_image_beyond_the_c_nodes_exact_range_is_refused_with_the_reason(
        images: dict) -> None:
    from firmware_sim.drive.boot import NoBootableImage

    tiny = replace(images["fcpid"], header=replace(images["fcpid"].header,
                                                   speed_fs_urad_s=100), _encoded=b"")
    with pytest.raises(NoBootableImage, match="64 bits"):
        CDriveNode(tiny, DriveConfig(node_id=NODE), lambda *_: None, None)


def test_a_deployment_through_the_node_reboots_on_trial_and_confirms_as_the_python_node(
        images: dict) -> None:
    """Erase, download, check over ISO-TP, ECUReset, the trial image running SYNC-driven
    until its confirmation writes the boot record: the same frames and the same flash."""
    from tests.keys import signed

    config = DriveConfig(node_id=NODE, provisioning=PROVISIONING, encoder_counts_per_rev=1 << 20,
                         confirm_ticks=40)
    pair = Pair(images["fcpid"], config)
    tester = ServiceTester(pair)
    new = signed(replace(images["pid"], header=replace(images["pid"].header,
                                                        security_counter=5),
                         _encoded=b"").to_bytes())
    now = 0
    assert tester.request(b"\x10\x02", now)[:2] == b"\x50\x02"
    seed = tester.request(b"\x27\x01", now)[2:]
    assert tester.request(b"\x27\x02" + uds.security_key(seed, ACCESS_SECRET), now) == \
        b"\x67\x02"
    erased = tester.request(b"\x31\x01\xff\x00", now)
    address = int.from_bytes(erased[5:9], "big")
    assert tester.request(b"\x34\x00\x44" + address.to_bytes(4, "big")
                          + len(new).to_bytes(4, "big"), now)[:2] == b"\x74\x20"
    for n, at in enumerate(range(0, len(new), uds.TRANSFER_BLOCK), start=1):
        assert tester.request(bytes((0x36, n)) + new[at:at + uds.TRANSFER_BLOCK], now)[0] == 0x76
    assert tester.request(b"\x37", now) == b"\x77"
    assert tester.request(b"\x31\x01\xff\x01", now) == b"\x71\x01\xff\x01\x00"
    assert tester.request(b"\x11\x01", now) == b"\x51\x01"   # reboots into the trial
    assert pair.python.trial
    sensor_id = fr.can_id(fr.Function.SENSOR, NODE)
    for k in range(80):
        t = (k + 1) * PERIOD
        pair.frame(fr.SYNC_ID, fr.SYNC.encode(k), t)
        pair.frame(sensor_id, fr.SENSOR.encode(1000 * k, k, k & 0xFF, 0x03), t + 100_000)
        pair.poll(t + 500_000)
    assert not pair.python.trial  # confirmed, in both (the flash compared every step)


def test_hostile_frames_on_every_identifier_get_the_python_nodes_answers(images: dict) -> None:
    """10⁵ frames of any length on the node's identifiers and others', SYNC and sensor
    frames among them in and out of turn, setpoints with any controlword and mode, timers at
    any time: the C node answers as the Python node does, frame for frame."""
    config = DriveConfig(node_id=NODE, provisioning=PROVISIONING, encoder_counts_per_rev=1 << 20)
    pair = Pair(images["fcpid"], config)
    rng = random.Random(2026)
    states = set()
    ids = [fr.SYNC_ID, *(fr.can_id(f, NODE) for f in fr.Function), 0x123, 0x7FF, 0]
    now = 0
    for n in range(FRAMES):
        now += rng.choice((1, 1000, 100_000, 1_000_000, 20_000_000))
        identifier = rng.choice(ids)
        if identifier == fr.SYNC_ID and rng.random() < 0.8:
            data = fr.SYNC.encode(n & 0xFFFF)
        elif identifier == fr.can_id(fr.Function.SENSOR, NODE) and rng.random() < 0.8:
            data = fr.SENSOR.encode(rng.randrange(-(1 << 31), 1 << 31), rng.randrange(1 << 16),
                                    (pair.python.sync_tick + rng.choice((0, 0, 1))) & 0xFF,
                                    rng.randrange(256))
        elif identifier == fr.can_id(fr.Function.SETPOINT, NODE) and rng.random() < 0.8:
            data = fr.SETPOINT.encode(rng.choice((0x06, 0x07, 0x0F, 0x80, rng.randrange(1 << 16))),
                                      rng.randrange(6), 0, rng.randrange(-(1 << 31), 1 << 31))
        else:
            data = rng.randbytes(rng.randrange(9))
        if n % 500 == 0:  # now and then a tester enables the drive (from a fault, too)
            for controlword in (0x80, 0x00, 0x06, 0x07, 0x0F):
                pair.frame(fr.can_id(fr.Function.SETPOINT, NODE),
                           fr.SETPOINT.encode(controlword, 1, 0, 1 << 20), now)
                states.add(pair.python.state)
        pair.frame(identifier, data, now)
        states.add(pair.python.state)
        if rng.random() < 0.3:
            pair.poll(now + rng.choice((0, 500_000)))
    assert pair.python.counters.received >= FRAMES
    assert states >= {DriveState.OPERATION_ENABLED, DriveState.FAULT}, states
