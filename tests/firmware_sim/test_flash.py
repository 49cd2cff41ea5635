"""Flash-equivalent deployment: the drive always boots a valid image, whatever happens."""

from __future__ import annotations

import struct
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_sim.drive.node import DriveConfig, DriveNode
from firmware_sim.flash import (
    FLASH_SIZE,
    SECTOR_SIZE,
    SLOT_SECTORS,
    Flash,
    PowerLoss,
    read_boot_record,
)
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol.image import ControllerImage
from protocol.uds import CheckStatus, Nrc
from tests.firmware_sim.harness import Harness, deploy
from tests.keys import (
    OTHER_SIGNING_KEY,
    PROVISIONING,
    altered_after_signing,
    design_offset,
    signed,
)


@pytest.fixture()
def images(reference_params: ControllerParams) -> tuple[ControllerImage, ControllerImage]:
    old = build_controller_image(reference_params)
    new = build_controller_image(replace(reference_params, kp=6.5))
    return old, new


def boot_crc(path: Path) -> int:
    """What a drive powering up from this flash file runs. Booting writes the boot record,
    so it boots a copy and leaves the file as it was."""
    copy = path.with_name(path.name + ".boot")
    copy.write_bytes(path.read_bytes())
    drive = DriveNode(None, DriveConfig(node_id=1), lambda *a: None, flash=Flash(copy))
    return drive.image.crc32


def fresh(tmp_path: Path, image: ControllerImage) -> tuple[Path, Flash]:
    path = tmp_path / "flash.bin"
    path.unlink(missing_ok=True)
    return path, Flash(path)


def test_complete_deployment_boots_the_new_image_on_trial_then_confirms(
        tmp_path: Path, images) -> None:
    old, new = images
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    steps = deploy(h, signed(new.to_bytes()))
    assert steps["download"][:2] == b"\x74\x20"
    assert steps["check"][4] == CheckStatus.OK
    assert h.drive.image.crc32 == new.crc32 and h.drive.trial
    h.net.run(1100)  # healthy periods: the trial image is confirmed
    assert not h.drive.trial
    assert boot_crc(path) == new.crc32  # a restart from the flash file runs it


def test_unconfirmed_trial_image_rolls_back(tmp_path: Path, images) -> None:
    old, new = images
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    deploy(h, signed(new.to_bytes()))
    assert h.drive.image.crc32 == new.crc32 and h.drive.trial
    assert boot_crc(path) == old.crc32  # the next boot, without confirmation, rolls back


def _cut_points(old: ControllerImage, new: ControllerImage, tmp_path: Path) -> dict[str, list]:
    """Byte counts (from the first flash write of the deployment) at which to cut power."""
    erase = SLOT_SECTORS * SECTOR_SIZE
    size = len(signed(new.to_bytes()))
    image = size + (-size % 8)
    return {"erase": [0, 1, 4095, 4096, 9000, erase - 1],
            "transfer": [erase + round(i * (image - 1) / 20) for i in range(21)],
            "boot record": [erase + image + k for k in (0, 1, 2000, 4095, 4096, 4100, 4119)]}


@pytest.mark.parametrize("phase", ["erase", "transfer", "boot record"])
def test_power_cut_at_any_point_leaves_a_valid_image(tmp_path: Path, images, phase: str) -> None:
    old, new = images
    points = _cut_points(old, new, tmp_path)[phase]
    assert len(points) >= (20 if phase == "transfer" else 5)
    for cut in points:
        path, flash = fresh(tmp_path, old)
        h = Harness(old, flash=flash)
        flash.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            deploy(h, signed(new.to_bytes()))
        assert len(path.read_bytes()) == FLASH_SIZE
        crc = boot_crc(path)
        assert crc in (old.crc32, new.crc32), (phase, cut)
        if phase != "boot record":
            assert crc == old.crc32, (phase, cut)  # never an image that was not verified


def test_power_cut_during_trial_bookkeeping_still_boots(tmp_path: Path, images) -> None:
    old, new = images
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    deploy(h, signed(new.to_bytes()))
    for cut in (0, 1, 100, 4095, 4100):  # the boot-record write of the next power-up
        flash2 = Flash(path)
        flash2.power_cut_after(cut)
        with pytest.raises(PowerLoss):
            DriveNode(None, DriveConfig(node_id=1), lambda *a: None, flash=flash2)
        assert boot_crc(path) in (old.crc32, new.crc32)


def test_corrupted_or_foreign_images_are_never_booted(tmp_path: Path, images,
                                                      reference_params: ControllerParams
                                                      ) -> None:
    old, new = images
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    steps = deploy(h, signed(new.to_bytes()), corrupt_at=500)
    assert steps["check"][4] == CheckStatus.CRC
    assert h.drive.image.crc32 == old.crc32
    foreign = build_controller_image(replace(reference_params, axis_id=7))
    steps = deploy(h, signed(foreign.to_bytes()))
    assert steps["check"][4] == CheckStatus.WRONG_TARGET
    assert boot_crc(path) == old.crc32


def test_wrong_sequence_duplicates_and_dropped_frames(tmp_path: Path, images) -> None:
    old, new = images
    data = signed(new.to_bytes())
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    # a repeated block is acknowledged and not written twice; a skipped counter is refused,
    # and the refusal ends the deployment: nothing more is taken without a new unlock
    h.unlock(b"\x10\x02")
    erased = h.uds(b"\x31\x01\xff\x00")
    address = struct.unpack(">I", erased[5:9])[0]
    h.uds(b"\x34\x00\x44" + struct.pack(">II", address, len(data)))
    assert h.uds(b"\x31\x01\xff\x01")[4] == CheckStatus.INCOMPLETE  # nothing arrived yet
    h.unlock(b"\x10\x02")
    erased = h.uds(b"\x31\x01\xff\x00")
    h.uds(b"\x34\x00\x44" + struct.pack(">II", address, len(data)))
    assert h.uds(b"\x36\x01" + data[:1024]) == b"\x76\x01"
    assert h.uds(b"\x36\x01" + data[:1024]) == b"\x76\x01"  # duplicate: fine
    assert h.uds(b"\x36\x03" + data[1024:2048]) == \
        bytes((0x7F, 0x36, Nrc.WRONG_BLOCK_SEQUENCE_COUNTER))
    assert h.uds(b"\x36\x02" + data[1024:2048]) == bytes((0x7F, 0x36, Nrc.SECURITY_ACCESS_DENIED))
    assert h.uds(b"\x31\x01\xff\x01") == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    # frames lost or doubled on the bus: the request never completes, nothing is armed
    state = {"n": 0}

    def lossy(frame: bytes) -> list[bytes]:
        state["n"] += 1
        if frame[0] >> 4 == 2 and state["n"] % 37 == 0:
            return []
        if frame[0] >> 4 == 2 and state["n"] % 53 == 0:
            return [frame, frame]
        return [frame]

    h2 = Harness(old, flash=Flash(path), frame_filter=lossy)
    steps = deploy(h2, data)
    check = steps["check"]
    assert check is None or check[0] == 0x7F or check[4] != CheckStatus.OK
    assert boot_crc(path) == old.crc32


def test_nothing_is_written_without_security_access(tmp_path: Path, images) -> None:
    old, _ = images
    _, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    before = flash.bytes_written
    assert h.uds(b"\x31\x01\xff\x00") == bytes((0x7F, 0x31, Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION))
    h.uds(b"\x10\x02")
    assert h.uds(b"\x31\x01\xff\x00") == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    assert h.uds(b"\x34\x00\x44" + bytes(8)) == bytes((0x7F, 0x34, Nrc.SECURITY_ACCESS_DENIED))
    assert flash.bytes_written == before


def test_programming_needs_a_disabled_axis(tmp_path: Path, images) -> None:
    old, _ = images
    _, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    h.enable()
    assert h.uds(b"\x10\x02") == bytes((0x7F, 0x10, Nrc.CONDITIONS_NOT_CORRECT))


def test_abandoned_transfer_times_out(tmp_path: Path, images) -> None:
    old, _ = images
    path, flash = fresh(tmp_path, old)
    h = Harness(old, flash=flash)
    h.unlock(b"\x10\x02")
    erased = h.uds(b"\x31\x01\xff\x00")
    address = struct.unpack(">I", erased[5:9])[0]
    h.uds(b"\x34\x00\x44" + struct.pack(">II", address, 2048))
    h.net.run(5200)  # S3: the session falls back to default and the transfer is dropped
    assert h.uds(b"\x36\x01" + bytes(1024))[2] == Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION
    assert boot_crc(path) == old.crc32


def with_counter(image: ControllerImage, counter: int) -> ControllerImage:
    return replace(image, header=replace(image.header, security_counter=counter), _encoded=b"")


def refused(nrc: Nrc) -> bytes:
    return bytes((0x7F, 0x31, nrc))


@pytest.mark.parametrize("case", ["unsigned", "other key", "altered after signing",
                                  "signature damaged", "lower security counter"])
def test_unauthentic_images_are_refused_after_the_transfer(tmp_path: Path, images,
                                                            case: str) -> None:
    """Each is transferred completely, then refused with its own negative response; the boot
    record is untouched, and the drive runs its image before and after a reset."""
    old, new = images
    running = with_counter(old, 2)
    data = {
        "unsigned": lambda: new.to_bytes(),
        "other key": lambda: signed(with_counter(new, 2).to_bytes(), OTHER_SIGNING_KEY),
        "altered after signing": lambda: altered_after_signing(
            signed(with_counter(new, 2).to_bytes()), design_offset(new.to_bytes()) + 3),
        "signature damaged": lambda: signed(with_counter(new, 2).to_bytes())[:-1] + b"\0",
        "lower security counter": lambda: signed(with_counter(new, 1).to_bytes()),
    }[case]()
    nrc = {"unsigned": Nrc.IMAGE_NOT_SIGNED, "other key": Nrc.UNTRUSTED_KEY,
           "altered after signing": Nrc.INVALID_SIGNATURE,
           "signature damaged": Nrc.INVALID_SIGNATURE,
           "lower security counter": Nrc.SECURITY_COUNTER_TOO_LOW}[case]
    path, flash = fresh(tmp_path, running)
    h = Harness(running, flash=flash)
    record = read_boot_record(flash)[0]
    steps = deploy(h, data)
    assert all(t[:1] == b"\x76" for t in steps["transfer"]) and steps["exit"] == b"\x77"
    assert steps["check"] == refused(nrc)
    assert read_boot_record(flash)[0] == record  # nothing marked bootable
    assert h.drive.image == running and not h.drive.trial  # after the reset
    assert boot_crc(path) == running.crc32


def test_equal_counter_flashes_and_a_provisioned_downgrade_is_allowed(tmp_path: Path,
                                                                      images) -> None:
    old, new = images
    running = with_counter(old, 2)
    path, flash = fresh(tmp_path, running)
    h = Harness(running, flash=flash)
    assert deploy(h, signed(with_counter(new, 2).to_bytes()))["check"][4] == CheckStatus.OK
    assert h.drive.image == with_counter(new, 2) and h.drive.trial
    h.net.run(1100)  # healthy periods: confirmed
    assert not h.drive.trial and boot_crc(path) == with_counter(new, 2).crc32
    lenient = replace(PROVISIONING, allow_lower_security_counter=True)
    _, flash2 = fresh(tmp_path, running)
    h2 = Harness(running, flash=flash2, provisioning=lenient)
    downgrade = with_counter(new, 0)
    assert deploy(h2, signed(downgrade.to_bytes()))["check"][4] == CheckStatus.OK
    assert h2.drive.image == downgrade and h2.drive.trial


def test_provisioning_lives_in_the_flash_and_survives_a_restart(tmp_path: Path, images) -> None:
    old, new = images
    path, flash = fresh(tmp_path, old)
    Harness(old, flash=flash)  # the factory: provisioning written into the flash
    # a drive built from the file alone (no keys in its configuration) has them
    drive = DriveNode(None, DriveConfig(node_id=1), lambda *a: None, flash=Flash(path))
    assert drive.provisioning == PROVISIONING
    h = Harness(old, flash=Flash(path), provisioning=None)
    assert h.drive.provisioning == PROVISIONING
    assert deploy(h, signed(new.to_bytes()))["check"][4] == CheckStatus.OK
