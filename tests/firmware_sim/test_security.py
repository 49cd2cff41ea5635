"""Security access on a bus others listen to: no observed exchange unlocks the drive again.

The CRC forgery of the old key, keys derived from an observed pair, and a recorded flashing
session played back (python-can log) are all refused, and nothing is written. Lock-out after
wrong keys works as before.
"""

from __future__ import annotations

import struct
import threading
import zlib
from dataclasses import replace
from pathlib import Path

import can
import pytest

from firmware_sim.flash import Flash, read_boot_record
from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from firmware_sim.runner import SimRunner
from firmware_sim.transport import PythonCanPort
from host.client import DriveClient
from host.flash import flash_image
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol import frames as fr
from protocol import uds
from protocol.frames import Function
from protocol.image import ControllerImage
from protocol.uds import Nrc
from tests.firmware_sim.harness import Harness
from tests.keys import ACCESS_SECRET, PROVISIONING, seeded_random, signed

REQUEST_ID = fr.can_id(Function.SERVICE_REQUEST, 1)
RESPONSE_ID = fr.can_id(Function.SERVICE_RESPONSE, 1)


@pytest.fixture()
def images(reference_params: ControllerParams) -> tuple[ControllerImage, ControllerImage]:
    return (build_controller_image(reference_params),
            build_controller_image(replace(reference_params, kp=6.5)))


def observed_unlock(h: Harness) -> tuple[bytes, bytes]:
    """A legitimate unlock as a listener sees it: (seed, key)."""
    assert h.uds(b"\x10\x02")[0] == 0x50
    seed = h.uds(b"\x27\x01")[2:]
    key = uds.security_key(seed, ACCESS_SECRET)
    assert h.uds(b"\x27\x02" + key) == b"\x67\x02"
    return seed, key


def test_seeds_are_fresh_sized_and_from_the_injected_source(images) -> None:
    old, _ = images
    h = Harness(old, flash=Flash(), random_bytes=seeded_random(3))
    h.uds(b"\x10\x02")
    first = h.uds(b"\x27\x01")
    second = h.uds(b"\x27\x01")  # a new request, a new seed (the first is void)
    assert first[:2] == second[:2] == b"\x67\x01"
    assert len(first) == len(second) == 2 + uds.SEED_SIZE == 18
    assert first != second
    assert first[2:] == seeded_random(3)(uds.SEED_SIZE)  # repeatable in tests
    assert h.uds(b"\x27\x02" + uds.security_key(first[2:], ACCESS_SECRET)) == \
        bytes((0x7F, 0x27, Nrc.INVALID_KEY))  # only the latest seed's key counts
    h.uds(b"\x27\x01")
    assert h.uds(b"\x27\x02" + bytes(4)) == bytes((0x7F, 0x27, Nrc.INCORRECT_LENGTH))


def test_forged_keys_from_an_observed_pair_are_refused_and_nothing_is_written(
        images) -> None:
    old, _ = images
    flash = Flash()
    h = Harness(old, flash=flash, random_bytes=seeded_random(1))
    seed1, key1 = observed_unlock(h)
    assert h.uds(b"\x11\x01") == b"\x51\x01"  # the session ends; the attacker starts
    record_before = read_boot_record(flash)[0]
    written_before = flash.bytes_written
    assert h.uds(b"\x10\x02")[0] == 0x50

    def crc_delta(seed_a: bytes, seed_b: bytes) -> bytes:
        """The old attack's correction term, CRC-32(seed1 || 0...) ^ CRC-32(seed2 || 0...)."""
        zeros = bytes(len(ACCESS_SECRET))
        return (zlib.crc32(seed_a + zeros) ^ zlib.crc32(seed_b + zeros)).to_bytes(4, "big")

    def keyless(seed: bytes) -> bytes:
        return uds.security_key(seed, bytes(32))

    forgeries = [
        lambda seed2: key1,  # replay the observed key
        lambda seed2: bytes(a ^ b for a, b in zip(key1[:4], crc_delta(seed1, seed2),
                                                 strict=True)) + key1[4:],  # the CRC trick
        lambda seed2: bytes(a ^ b ^ c for a, b, c in zip(key1, keyless(seed1), keyless(seed2),
                                                         strict=True)),  # affine in general
    ]
    answers = []
    for forge in forgeries:
        seed2 = h.uds(b"\x27\x01")[2:]
        assert seed2 != seed1
        answers.append(h.uds(b"\x27\x02" + forge(seed2)))
    assert answers == [bytes((0x7F, 0x27, Nrc.INVALID_KEY)), bytes((0x7F, 0x27, Nrc.INVALID_KEY)),
                       bytes((0x7F, 0x27, Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS))]
    assert h.uds(b"\x31\x01\xff\x00") == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    assert h.uds(b"\x34\x00\x44" + struct.pack(">II", 0x6000, 1024)) == \
        bytes((0x7F, 0x34, Nrc.SECURITY_ACCESS_DENIED))
    assert flash.bytes_written == written_before
    assert read_boot_record(flash)[0] == record_before
    assert h.drive.image.crc32 == old.crc32


def test_lockout_as_before_even_for_the_right_key(images) -> None:
    old, _ = images
    flash = Flash()
    h = Harness(old, flash=flash)
    h.uds(b"\x10\x02")
    written_before = flash.bytes_written
    codes = []
    for _ in range(3):
        seed = h.uds(b"\x27\x01")[2:]
        codes.append(h.uds(b"\x27\x02" + bytes(uds.KEY_SIZE))[2])
    assert codes == [Nrc.INVALID_KEY, Nrc.INVALID_KEY, Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS]
    right = uds.security_key(seed, ACCESS_SECRET)
    assert h.uds(b"\x27\x02" + right)[2] == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED
    assert h.uds(b"\x27\x01")[2] == Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED
    for _ in range(5):  # 10 s of drive time, the session kept alive
        h.net.run(2000)
        assert h.uds(b"\x3e\x00") == b"\x7e\x00"
    seed = h.uds(b"\x27\x01")[2:]
    assert h.uds(b"\x27\x02" + uds.security_key(seed, ACCESS_SECRET)) == b"\x67\x02"
    assert flash.bytes_written == written_before


def test_an_unprovisioned_drive_cannot_be_unlocked(images) -> None:
    old, _ = images
    h = Harness(old, flash=Flash(), provisioning=None)
    h.uds(b"\x10\x02")
    assert h.uds(b"\x27\x01") == bytes((0x7F, 0x27, Nrc.CONDITIONS_NOT_CORRECT))
    assert h.uds(b"\x27\x02" + bytes(uds.KEY_SIZE)) == \
        bytes((0x7F, 0x27, Nrc.REQUEST_SEQUENCE_ERROR))
    assert h.uds(b"\x31\x01\xff\x00") == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))


def record_flashing_session(tmp_path: Path, old: ControllerImage, image_bytes: bytes,
                            drive_seed: int) -> Path:
    """``fcpid flash``'s real path (udsoncan over can-isotp) to a drive on a python-can virtual
    bus, with a listener logging the whole bus to a python-can .log file."""
    channel = f"fcpid-replay-{drive_seed}-{id(tmp_path)}"
    net = Network(reference_platform().with_base("none"), {1: old}, flashes={1: Flash()},
                  provisioning={1: PROVISIONING}, random_bytes=seeded_random(drive_seed))
    sim_bus = can.Bus(interface="virtual", channel=channel)
    runner = SimRunner(net, [PythonCanPort(sim_bus)])
    thread = threading.Thread(target=runner.run, daemon=True)
    log = tmp_path / "session.log"
    recorder_bus = can.Bus(interface="virtual", channel=channel)
    logger = can.Logger(str(log))
    recorder = can.Notifier(recorder_bus, [logger], timeout=0.05)
    thread.start()
    host_bus = can.Bus(interface="virtual", channel=channel)
    try:
        with DriveClient(host_bus, 1, access_secret=ACCESS_SECRET, timeout_s=10.0) as client:
            result = flash_image(client, image_bytes)
        assert result["crc32"] == f"0x{net.drives[1].image.crc32:08x}"  # the session worked
    finally:
        runner.request_stop()
        thread.join(10)
        recorder.stop()
        logger.stop()
        for bus in (host_bus, recorder_bus, sim_bus):
            bus.shutdown()
    return log


def replay(log: Path, h: Harness) -> list[bytes]:
    """Play the tester's frames of a recorded session back to the drive of ``h``, one per
    control period, in their recorded order; returns the drive's single-frame answers."""
    sent = [bytes(m.data) for m in can.LogReader(str(log)) if m.arbitration_id == REQUEST_ID]
    assert len(sent) > 100  # a whole download, not a fragment
    start = len(h.frames)
    for data in sent:
        h.net.inject(REQUEST_ID, data)
        h.net.step()
    return [f.data[1:1 + f.data[0]] for f in h.frames[start:]
            if f.arbitration_id == RESPONSE_ID and f.data[0] >> 4 == 0]


def test_a_replayed_flashing_session_is_refused_and_nothing_is_written(
        tmp_path: Path, images) -> None:
    old, new = images
    log = record_flashing_session(tmp_path, old, signed(new.to_bytes()), drive_seed=1)
    # a fresh drive with the same provisioning: its seed is new, the recorded key is not its
    flash = Flash()
    h = Harness(old, flash=flash, random_bytes=seeded_random(2), frame_filter=lambda d: [])
    written_before = flash.bytes_written
    answers = replay(log, h)
    assert bytes((0x7F, 0x27, Nrc.INVALID_KEY)) in answers
    assert bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED)) in answers  # the erase
    assert bytes((0x7F, 0x34, Nrc.SECURITY_ACCESS_DENIED)) in answers  # the download
    assert b"\x67\x02" not in answers and not any(a.startswith(b"\x76") for a in answers)
    assert flash.bytes_written == written_before
    assert h.drive.image.crc32 == old.crc32 and not h.drive.trial


def test_the_same_replay_to_a_drive_whose_seed_repeats_would_flash_it(
        tmp_path: Path, images) -> None:
    """The control: with the recorded drive's random source the replay is a faithful session
    (it unlocks and flashes), so only the fresh seed stops it above."""
    old, new = images
    log = record_flashing_session(tmp_path, old, signed(new.to_bytes()), drive_seed=1)
    h = Harness(old, flash=Flash(), random_bytes=seeded_random(1), frame_filter=lambda d: [])
    answers = replay(log, h)
    assert b"\x67\x02" in answers
    assert h.drive.image.crc32 == new.crc32 and h.drive.trial
