"""The C drive's UDS server (firmware/src/fcpid_uds.c) against its reference model, the
Python drive's (firmware_sim/drive/services.py, programming.py): given the same flash, drive
facts, seeds, clock and requests, the two give the same response byte for byte, write the
same flash, count the same rejections and reach the same session and unlock state — over a
whole deployment with every refusal, and over the request sequences hypothesis draws from
sessions, seeds, keys, erases, downloads, blocks, checks, garbage and the passing of time."""

from __future__ import annotations

import random
from dataclasses import dataclass, replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware.boot import HostBootloader
from firmware.uds import CUdsServer, DriveFacts
from firmware_sim.drive import boot as pyboot
from firmware_sim.drive.config import Counters, DriveConfig
from firmware_sim.drive.sequencer import Sequencer
from firmware_sim.drive.services import UdsServer
from firmware_sim.flash import SLOT_BASE, Flash, read_provisioning, write_provisioning
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol import uds
from protocol.frames import DriveState
from protocol.image import ControllerImage
from protocol.uds import Nrc
from tests.keys import (
    ACCESS_SECRET,
    OTHER_SIGNING_KEY,
    PROVISIONING,
    altered_after_signing,
    design_offset,
    signed,
)

IDENTITY = (1, 0)
SECOND = 1_000_000_000


def _variant(params: ControllerParams, kp: float, counter: int, axis: int = 0) -> ControllerImage:
    image = build_controller_image(replace(params, kp=kp))
    return replace(image, header=replace(image.header, security_counter=counter, hardware_id=1,
                                         axis_id=axis), _encoded=b"")


class Downloads(dict):
    def __repr__(self) -> str:
        return f"<{len(self)} downloads>"


@dataclass
class World:
    factory: ControllerImage
    downloads: Downloads
    """What a tester may download, by name: the good one and one of each refusal."""


def make_world(reference_params: ControllerParams) -> World:
    factory = _variant(reference_params, reference_params.kp, 2)
    good = _variant(reference_params, 6.5, 3).to_bytes()
    return World(factory, Downloads({
        "signed": signed(good),
        "unsigned": good,
        "other key": signed(good, OTHER_SIGNING_KEY),
        "altered": altered_after_signing(signed(good), design_offset(good)),
        "lower counter": signed(_variant(reference_params, 7.0, 1).to_bytes()),
        "wrong axis": signed(_variant(reference_params, 7.5, 3, axis=1).to_bytes()),
        "truncated": signed(good)[:500],
    }))


@pytest.fixture(scope="module")
def world(reference_params: ControllerParams) -> World:
    return make_world(reference_params)


class PythonDrive:
    """What the Python UdsServer reads of a drive, and nothing more."""

    def __init__(self, flash: Flash, facts: DriveFacts, image: ControllerImage,
                 random_bytes) -> None:
        self.config = DriveConfig(random_bytes=random_bytes)
        self.counters = Counters()
        self.state = DriveState(facts.state)
        self.flash = flash if facts.has_flash else None
        self.provisioning = read_provisioning(flash)
        self.boot_slot, self.trial = facts.boot_slot, facts.trial
        self.identity = facts.identity
        self.image = image
        self.announcements = 0
        self.node_id = 1
        self.isotp = type("NoErrors", (), {"errors": 0})()
        self.watchdog_ticks, self.telemetry_divider, self.telemetry_mask = 10, 1, 0x0F
        self.motion_threshold_q31 = 1 << 20
        self.sequencer = Sequencer()
        self.controller = type("Angle", (), {"theta": 0})()
        self.sync_tick = 0
        self.image_changes = 0

    def set_telemetry(self, divider: int | None = None, mask: int | None = None) -> None:
        if divider is not None:
            self.telemetry_divider = divider
        if mask is not None:
            self.telemetry_mask = mask
        self.announce()

    def load_image(self, image: ControllerImage) -> None:
        self.image = image
        self.image_changes += 1

    def announce(self) -> None:
        self.announcements += 1

    def reboot(self) -> None:
        pass


class Pair:
    """The Python and the C server on copies of one flash."""

    def __init__(self, flash: Flash, facts: DriveFacts, image: ControllerImage) -> None:
        self.flash = flash
        self.c_board = HostBootloader(bytes(flash.data))
        self.drive = PythonDrive(flash, facts, image, random.Random(7).randbytes)
        self.python = UdsServer(self.drive)
        self.c = CUdsServer(facts, random.Random(7).randbytes)
        self.set_node()

    def set_node(self, counts: tuple[int, ...] = (0,) * 6,
                 faults: tuple[tuple[int, int], ...] = ()) -> None:
        """The same node facts and counts on both sides."""
        d = self.drive
        self.c.settings(d.config.serial_number, d.config.firmware_version, d.node_id,
                        d.config.encoder_counts_per_rev, d.watchdog_ticks, d.telemetry_divider,
                        d.telemetry_mask, d.motion_threshold_q31)
        c = d.counters
        (c.received, c.rejected_length, c.rejected_id, c.ticks, c.missed_sensor,
         c.missed_sync) = counts
        c.faults[:] = list(faults)
        self.c.counters(*counts, list(faults))

    def request(self, request: bytes, now: int) -> bytes:
        expected = self.python.handle(request, now)
        got = self.c.handle(request, now)
        assert got == expected, f"request {request[:12].hex()}"
        self.check()
        return got

    def poll(self, now: int) -> None:
        self.python.poll(now)
        self.c.poll(now)
        self.check()

    def check(self) -> None:
        status = self.c.status
        assert self.c_board.flash == bytes(self.flash.data)
        assert status.rejected_service == self.drive.counters.rejected_service
        assert status.announcements == self.drive.announcements
        assert status.pending_reset == self.python.pending_reset
        assert (status.session, status.unlocked) == (int(self.python.session),
                                                     self.python.unlocked)
        d, q = self.drive, self.drive.sequencer
        c = self.c.sequencer()
        assert (c["state"], c["index"], c["ticks_run"], c["first_tick"]) == (
            int(q.state), q.index, q.ticks_run, q.first_tick & 0xFFFF_FFFF)
        assert c["step_count"] == len(q.steps)
        if q.state == 4:  # armed
            assert c["armed_sync_tick"] == q.armed_sync_tick
        if q.state == 1:  # running
            assert (c["k"], c["pos_ref"]) == (q.k, q.pos_ref)
        assert (c["image_changes"], c["watchdog_ticks"], c["motion_threshold_q31"]) == (
            d.image_changes, d.watchdog_ticks, d.motion_threshold_q31)
        assert c["telemetry"] == d.telemetry_divider | d.telemetry_mask << 16

    def key(self) -> bytes:
        """The key the Python server's seed on offer expects (none on offer: a wrong one)."""
        seed = self.python.seed
        return uds.security_key(seed, ACCESS_SECRET) if seed else bytes(uds.KEY_SIZE)


def _drive(world: World, provisioned: bool = True, state: int = DriveState.SWITCH_ON_DISABLED,
           has_flash: bool = True) -> Pair:
    flash = Flash(None)
    if provisioned:
        write_provisioning(flash, PROVISIONING)
    pyboot.install(flash, world.factory.to_bytes(), 0)
    facts = DriveFacts(int(state), 0, False, has_flash, IDENTITY,
                       world.factory.header.security_counter)
    return Pair(flash, facts, world.factory)


def _blocks(data: bytes) -> list[bytes]:
    return [data[i:i + uds.TRANSFER_BLOCK] for i in range(0, len(data), uds.TRANSFER_BLOCK)]


def deploy(pair: Pair, data: bytes, now: int = 0) -> bytes:
    """A whole deployment of ``data``; returns the check's response."""
    pair.request(b"\x10\x02", now)
    pair.request(b"\x27\x01", now)
    assert pair.request(b"\x27\x02" + pair.key(), now) == b"\x67\x02"
    erased = pair.request(b"\x31\x01\xff\x00", now)
    assert erased[:5] == b"\x71\x01\xff\x00\x01"
    pair.request(b"\x34\x00\x44" + SLOT_BASE[1].to_bytes(4, "big")
                 + len(data).to_bytes(4, "big"), now)
    for counter, block in enumerate(_blocks(data), start=1):
        assert pair.request(bytes((0x36, counter & 0xFF)) + block, now)[0] == 0x76
    pair.request(b"\x37", now)
    return pair.request(b"\x31\x01\xff\x01", now)


@pytest.mark.parametrize(("name", "expected"), [
    ("signed", b"\x71\x01\xff\x01\x00"),
    ("unsigned", bytes((0x7F, 0x31, Nrc.IMAGE_NOT_SIGNED))),
    ("other key", bytes((0x7F, 0x31, Nrc.UNTRUSTED_KEY))),
    ("altered", bytes((0x7F, 0x31, Nrc.INVALID_SIGNATURE))),
    ("lower counter", bytes((0x7F, 0x31, Nrc.SECURITY_COUNTER_TOO_LOW))),
    ("wrong axis", b"\x71\x01\xff\x01" + bytes((uds.CheckStatus.WRONG_TARGET,))),
    ("truncated", b"\x71\x01\xff\x01" + bytes((uds.CheckStatus.CRC,))),  # 0xFF after it
])
def test_a_deployment_and_each_refusal_answer_as_the_python_drive(world: World, name: str,
                                                                  expected: bytes) -> None:
    pair = _drive(world)
    assert deploy(pair, world.downloads[name]) == expected
    record, _ = pyboot.read_boot_record(pair.flash)
    assert record is not None and (record.state == 2) == (name == "signed")  # armed only then
    assert not pair.c.status.unlocked  # one verdict per unlock


def test_an_unprovisioned_drive_a_drive_without_flash_and_an_enabled_one_refuse(
        world: World) -> None:
    pair = _drive(world, provisioned=False)
    pair.request(b"\x10\x02", 0)
    assert pair.request(b"\x27\x01", 0) == bytes((0x7F, 0x27, Nrc.CONDITIONS_NOT_CORRECT))
    pair = _drive(world, has_flash=False)
    pair.request(b"\x10\x02", 0)
    pair.request(b"\x27\x01", 0)
    pair.request(b"\x27\x02" + pair.key(), 0)
    assert pair.request(b"\x31\x01\xff\x00", 0) == bytes((0x7F, 0x31,
                                                         Nrc.CONDITIONS_NOT_CORRECT))
    pair = _drive(world, state=DriveState.OPERATION_ENABLED)
    assert pair.request(b"\x10\x02", 0) == bytes((0x7F, 0x10, Nrc.CONDITIONS_NOT_CORRECT))


def test_three_wrong_keys_lock_security_access_out_for_ten_seconds(world: World) -> None:
    pair = _drive(world)
    pair.request(b"\x10\x03", 0)
    answers = []
    for _ in range(3):
        pair.request(b"\x27\x01", 0)
        answers.append(pair.request(b"\x27\x02" + bytes(16), 0)[2])
    assert answers == [Nrc.INVALID_KEY, Nrc.INVALID_KEY, Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS]
    pair.request(b"\x3e\x00", 4 * SECOND)
    assert pair.request(b"\x27\x01", 9 * SECOND)[2] == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED
    assert pair.request(b"\x27\x01", 10 * SECOND)[:2] == b"\x67\x01"
    pair.poll(16 * SECOND)  # S3: back to default, locked
    assert pair.c.status.session == uds.Session.DEFAULT


U32 = st.integers(0, 0xFFFF_FFFF)
KNOWN_DIDS = [int(d) for d in uds.Did if d != uds.Did.PARAMETER_BASE] + sorted(
    uds.PARAMETER_BY_DID)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(dids=st.lists(st.sampled_from(KNOWN_DIDS) | st.integers(0, 0xFFFF), min_size=0,
                     max_size=40),
       counts=st.tuples(*[U32] * 6),
       faults=st.lists(st.tuples(U32, U32), max_size=16),
       odd=st.booleans())
def test_every_data_identifier_reads_as_the_python_drive(world: World, dids: list[int],
                                                         counts: tuple[int, ...],
                                                         faults: list, odd: bool) -> None:
    pair = _drive(world)
    pair.set_node(counts, tuple(faults))
    request = b"\x22" + b"".join(did.to_bytes(2, "big") for did in dids) + (b"\x01" if odd
                                                                           else b"")
    pair.request(request, 0)


def test_a_read_of_every_identifier_and_one_too_long(world: World) -> None:
    pair = _drive(world)
    pair.set_node((1, 2, 3, 4, 5, 6), ((0x1001, 7), (0x2002, 9)))
    everything = b"\x22" + b"".join(did.to_bytes(2, "big") for did in KNOWN_DIDS)
    assert pair.request(everything, 0)[0] == 0x62
    header = uds.Did.IMAGE_HEADER.to_bytes(2, "big")
    too_long = b"\x22" + header * 120 + b"\x12\x34"  # past 4095 bytes, then unknown
    assert pair.request(too_long, 0)[2] == Nrc.REQUEST_OUT_OF_RANGE
    assert pair.request(b"\x22" + header * 120, 0)[2] == Nrc.INCORRECT_LENGTH


SETTING_DIDS = [uds.Did.WATCHDOG_TICKS, uds.Did.TELEMETRY_DIVIDER, uds.Did.TELEMETRY_FRAMES,
                uds.Did.MOTION_THRESHOLD]
VALUES = st.one_of(st.integers(-(1 << 31), (1 << 31) - 1),
                   st.sampled_from([0, 1, -1, 255, 256, 32767, 32768, 40000, -32769, 65535,
                                    65536, 62, 63, (1 << 31) - 1, -(1 << 31)]))


def _unlock(pair: Pair, session: bytes = b"\x10\x03") -> None:
    pair.request(session, 0)
    pair.request(b"\x27\x01", 0)
    assert pair.request(b"\x27\x02" + pair.key(), 0) == b"\x67\x02"


@settings(max_examples=400, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(writes=st.lists(st.tuples(st.sampled_from(SETTING_DIDS + sorted(uds.PARAMETER_BY_DID))
                                 | st.integers(0, 0xFFFF), VALUES, st.sampled_from([1, 2, 4, 5])),
                       min_size=1, max_size=8),
       unlocked=st.booleans(), enabled=st.booleans())
def test_writes_of_settings_and_parameters_answer_as_the_python_drive(
        world: World, writes: list, unlocked: bool, enabled: bool) -> None:
    pair = _drive(world)
    if unlocked:
        _unlock(pair)
    if enabled:
        pair.drive.state = DriveState.OPERATION_ENABLED
        pair.c.motion(int(DriveState.OPERATION_ENABLED), 0, 0, 0)
    for did, value, size in writes:
        word = (value & 0xFFFF_FFFF).to_bytes(4, "big")
        data = word[4 - size:] if size <= 4 else word + bytes(size - 4)  # right and wrong sizes
        pair.request(b"\x2e" + int(did).to_bytes(2, "big") + data, 0)
        pair.request(b"\x22" + int(uds.Did.ACTIVE_IMAGE_CRC).to_bytes(2, "big") + (
            int(did).to_bytes(2, "big") if did in uds.PARAMETER_BY_DID else b""), 0)


SEGMENT = st.tuples(st.integers(0, 4), st.integers(0, 2), st.sampled_from(
    [0, 1, 2, 5, (1 << 31) - 1, 1 << 31]), st.integers(-(1 << 31), (1 << 31) - 1),
    st.integers(-(1 << 31), (1 << 31) - 1))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(routines=st.lists(st.tuples(st.sampled_from([0x0200, 0x0202, 0x0201]),
                                   st.integers(1, 4),
                                   st.lists(SEGMENT, max_size=3), st.integers(0, 0xFFFF)),
                         min_size=1, max_size=6),
       enabled=st.booleans(), theta=st.integers(-(1 << 40), 1 << 40),
       ticks=st.integers(0, 0xFFFF_FFFF), sync_tick=st.integers(0, 0xFFFF), unlocked=st.booleans())
def test_the_sequencer_and_fault_log_routines_answer_as_the_python_drive(
        world: World, routines: list, enabled: bool, theta: int, ticks: int, sync_tick: int,
        unlocked: bool) -> None:
    pair = _drive(world)
    pair.set_node((0, 0, 0, ticks, 0, 0), ((1, 2), (3, 4)))
    if unlocked:
        _unlock(pair)
    state = DriveState.OPERATION_ENABLED if enabled else DriveState.SWITCH_ON_DISABLED
    pair.drive.state, pair.drive.controller.theta, pair.drive.sync_tick = state, theta, sync_tick
    pair.c.motion(int(state), theta, ticks, sync_tick)
    for routine, control, segments, at_tick in routines:
        record = b"".join(bytes((mode, flags)) + duration.to_bytes(4, "big")
                          + start.to_bytes(4, "big", signed=True)
                          + end.to_bytes(4, "big", signed=True)
                          for mode, flags, duration, start, end in segments)
        if routine == 0x0202 and control == 1:
            record = at_tick.to_bytes(2, "big") + record
        pair.request(bytes((0x31, control)) + routine.to_bytes(2, "big") + record, 0)
    pair.request(b"\x22\xfd\x10", 0)  # the fault log, cleared or not


def test_one_download_per_erase_and_whole_blocks_but_the_last(world: World) -> None:
    data = world.downloads["signed"]
    pair = _drive(world)
    for request in (b"\x10\x02", b"\x27\x01"):
        pair.request(request, 0)
    pair.request(b"\x27\x02" + pair.key(), 0)
    pair.request(b"\x31\x01\xff\x00", 0)
    download = b"\x34\x00\x44" + SLOT_BASE[1].to_bytes(4, "big") + len(data).to_bytes(4, "big")
    assert pair.request(download, 0)[0] == 0x74
    assert pair.request(download, 0) == bytes((0x7F, 0x34, Nrc.UPLOAD_DOWNLOAD_NOT_ACCEPTED))
    pair = _drive(world)
    for request in (b"\x10\x02", b"\x27\x01"):
        pair.request(request, 0)
    pair.request(b"\x27\x02" + pair.key(), 0)
    pair.request(b"\x31\x01\xff\x00", 0)
    pair.request(download, 0)
    assert pair.request(b"\x36\x01" + data[:100], 0) == bytes(
        (0x7F, 0x36, Nrc.INCORRECT_LENGTH))  # short, and not the last block


ACTION = st.one_of(
    st.sampled_from(["session 1", "session 2", "session 3", "session suppressed", "seed",
                     "key", "wrong key", "erase", "check", "download", "download elsewhere",
                     "next block", "repeat block", "skip block", "short block", "exit",
                     "tester", "reset",
                     "poll", "wait s3", "wait lockout", "routine results"]),
    st.binary(min_size=0, max_size=20).map(lambda b: ("garbage", b)),
    st.tuples(st.sampled_from([0x10, 0x11, 0x22, 0x27, 0x2E, 0x31, 0x34, 0x36, 0x37, 0x3E]),
              st.binary(max_size=14)).map(lambda t: ("service", bytes((t[0],)) + t[1])),
)


def _request_for(pair: Pair, action, data: bytes, progress: dict) -> bytes | None:
    """The request bytes an action sends (None: the action is a poll or a wait)."""
    if isinstance(action, tuple):
        return action[1]
    simple = {"session 1": b"\x10\x01", "session 2": b"\x10\x02", "session 3": b"\x10\x03",
              "session suppressed": b"\x10\x82", "seed": b"\x27\x01", "erase": b"\x31\x01\xff\x00",
              "check": b"\x31\x01\xff\x01", "exit": b"\x37", "tester": b"\x3e\x00",
              "reset": b"\x11\x01", "routine results": b"\x31\x03\xff\x00"}
    if action in simple:
        return simple[action]
    if action == "key":
        return b"\x27\x02" + pair.key()
    if action == "wrong key":
        return b"\x27\x02" + bytes(16)
    if action.startswith("download"):
        address = SLOT_BASE[1] if action == "download" else SLOT_BASE[0]
        progress["block"] = 0
        return b"\x34\x00\x44" + address.to_bytes(4, "big") + len(data).to_bytes(4, "big")
    blocks = _blocks(data)
    if action == "next block":
        progress["block"] += 1
    elif action in ("skip block", "short block"):
        progress["block"] += 2 if action == "skip block" else 1
    index = max(progress["block"], 1)
    block = blocks[min(index, len(blocks)) - 1]
    return bytes((0x36, index & 0xFF)) + (block[:100] if action == "short block" else block)


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(actions=st.lists(ACTION, max_size=30), download=st.sampled_from(
    ["signed", "unsigned", "other key", "altered", "lower counter", "wrong axis", "truncated"]),
    provisioned=st.booleans())
def test_any_request_sequence_gets_the_python_drives_answers(world: World, actions: list,
                                                             download: str,
                                                             provisioned: bool) -> None:
    pair = _drive(world, provisioned=provisioned)
    data = world.downloads[download]
    now, progress = 0, {"block": 0}
    for action in actions:
        now += 1_000_000
        if action == "poll":
            pair.poll(now)
            continue
        if action in ("wait s3", "wait lockout"):
            now += 5_000_000_001 if action == "wait s3" else 10 * SECOND
            pair.poll(now)
            continue
        request = _request_for(pair, action, data, progress)
        assert request is not None
        pair.request(request, now)


def _happy_path(data: bytes) -> list:
    return ["session 2", "seed", "key", "erase", "download",
            *["next block"] * len(_blocks(data)), "exit", "check"]


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(insertions=st.lists(st.tuples(st.integers(0, 40), ACTION), max_size=4),
       deletions=st.lists(st.integers(0, 40), max_size=2),
       download=st.sampled_from(["signed", "unsigned", "other key", "altered", "lower counter",
                                 "wrong axis", "truncated"]))
def test_a_deployment_disturbed_anywhere_gets_the_python_drives_answers(
        world: World, insertions: list, deletions: list, download: str) -> None:
    data = world.downloads[download]
    actions = _happy_path(data)
    for at in deletions:
        if actions:
            del actions[at % len(actions)]
    for at, action in insertions:
        actions.insert(at % (len(actions) + 1), action)
    pair = _drive(world)
    now, progress = 0, {"block": 0}
    for action in actions:
        now += 1_000_000
        if action in ("poll", "wait s3", "wait lockout"):
            now += {"poll": 0, "wait s3": 5_000_000_001, "wait lockout": 10 * SECOND}[action]
            pair.poll(now)
            continue
        pair.request(_request_for(pair, action, data, progress) or b"", now)


def test_a_parameter_write_makes_a_new_image_as_the_python_drive_does(world: World) -> None:
    pair = _drive(world)
    crc = b"\x22" + int(uds.Did.ACTIVE_IMAGE_CRC).to_bytes(2, "big")
    before = pair.request(crc, 0)
    _unlock(pair)
    kp = uds.PARAMETER_DIDS["kp_q23"].to_bytes(2, "big")
    assert pair.request(b"\x2e" + kp + (5 << 23).to_bytes(4, "big"), 0) == b"\x6e" + kp
    after = pair.request(crc, 0)
    assert after != before and pair.drive.image_changes == 1
    assert pair.request(b"\x22" + kp, 0) == b"\x62" + kp + (5 << 23).to_bytes(4, "big")
    f_k = uds.PARAMETER_DIDS["cw.f_k_q15"].to_bytes(2, "big")  # above f_max: refused
    assert pair.request(b"\x2e" + f_k + (32000).to_bytes(4, "big"), 0)[2] == \
        Nrc.REQUEST_OUT_OF_RANGE
    assert pair.request(crc, 0) == after  # nothing changed
    f_max = uds.PARAMETER_DIDS["cw.f_max_q15"].to_bytes(2, "big")  # beyond its int16
    assert pair.request(b"\x2e" + f_max + (40000).to_bytes(4, "big"), 0)[2] == \
        Nrc.REQUEST_OUT_OF_RANGE
