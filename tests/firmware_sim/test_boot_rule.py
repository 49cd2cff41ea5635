"""The boot rule and the session rule against a hostile tester (firmware_sim/drive/boot.py,
services.py): bytes that failed a check never boot, and an unlock never outlives the tester
that made it. The attacks of the security review, then the same generalised over every
sequence of up to four operations."""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from firmware_sim.drive.boot import NoBootableImage, boot
from firmware_sim.drive.node import DriveConfig, DriveNode
from firmware_sim.flash import (
    SLOT_BASE,
    Flash,
    PowerLoss,
    read_boot_record,
    slot_bytes,
    write_boot_record,
)
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol import uds
from protocol.image import ControllerImage
from protocol.uds import CheckStatus, Nrc
from tests.firmware_sim.harness import Harness, deploy
from tests.keys import ACCESS_SECRET, OTHER_SIGNING_KEY, PROVISIONING, signed

ERASE = b"\x31\x01\xff\x00"
CHECK = b"\x31\x01\xff\x01"


def with_counter(image: ControllerImage, counter: int) -> ControllerImage:
    return replace(image, header=replace(image.header, security_counter=counter), _encoded=b"")


@dataclass(frozen=True)
class Images:
    factory: ControllerImage
    """Installed at the factory (counter 2, unsigned: the factory's word is its trust)."""
    good: ControllerImage
    """Counter 3, the bytes flashed signed by the drive's key."""
    unsigned: ControllerImage
    other_key: ControllerImage
    lower: ControllerImage
    """Counter 1, signed by the drive's key: refused, the running image has 2."""

    def data(self, kind: str) -> bytes:
        return {"signed": signed(self.good.to_bytes()),
                "unsigned": self.unsigned.to_bytes(),
                "other key": signed(self.other_key.to_bytes(), OTHER_SIGNING_KEY),
                "lower counter": signed(self.lower.to_bytes())}[kind]

    @property
    def trusted(self) -> set[int]:
        """CRCs of the images that may ever run: the factory's and the one signed image."""
        return {self.factory.crc32, self.good.crc32}


@pytest.fixture(scope="module")
def images(reference_params: ControllerParams) -> Images:
    def variant(kp: float, counter: int) -> ControllerImage:
        return with_counter(build_controller_image(replace(reference_params, kp=kp)), counter)

    return Images(variant(reference_params.kp, 2), variant(6.5, 3), variant(7.0, 3),
                  variant(7.5, 3), variant(8.0, 1))


def drive(flash: Flash, images: Images) -> Harness:
    """The drive powering up from ``flash`` (the factory image installed into a blank one)."""
    return Harness(images.factory, flash=flash)


def resets(h: Harness, n: int) -> None:
    for _ in range(n):
        assert h.uds(b"\x11\x01") == b"\x51\x01"


def test_a_refused_unsigned_image_never_boots_after_a_signed_one_was_armed(images) -> None:
    """The review's attack: a signed image arms a trial, an unsigned one is downloaded over it
    and refused, then two resets. The erase of the armed slot disarmed the trial and forgot
    the slot, so the unsigned bytes have no digest: the confirmed image runs, and its
    security counter stays."""
    flash = Flash()
    h = drive(flash, images)
    assert deploy(h, images.data("signed"), reset=False)["check"][4] == CheckStatus.OK
    steps = deploy(h, images.data("unsigned"), reset=False)
    assert steps["check"] == bytes((0x7F, 0x31, Nrc.IMAGE_NOT_SIGNED))
    resets(h, 2)
    assert h.drive.image.crc32 == images.factory.crc32 and not h.drive.trial
    h.net.run(1100)  # what once confirmed the unsigned image
    resets(h, 1)
    assert h.drive.image.crc32 == images.factory.crc32
    assert h.drive.image.header.security_counter == 2


def test_a_refused_image_never_boots_by_fallback_either(images) -> None:
    """Even with the running slot damaged, the refused bytes in the other slot do not run."""
    flash = Flash()
    h = drive(flash, images)
    deploy(h, images.data("unsigned"), reset=False)
    assert slot_bytes(flash, 1)[:16] == images.unsigned.to_bytes()[:16]  # they are there
    flash.data[SLOT_BASE[0] + 100] ^= 0xFF  # the confirmed image rots
    with pytest.raises(NoBootableImage, match="not verified"):
        boot(flash, (1, 1))


def test_the_confirmed_image_cannot_be_erased_while_a_trial_runs(images) -> None:
    flash = Flash()
    h = drive(flash, images)
    deploy(h, images.data("signed"))  # the reset boots it on trial
    assert h.drive.trial and h.drive.image.crc32 == images.good.crc32
    h.unlock(b"\x10\x02")
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.CONDITIONS_NOT_CORRECT))
    resets(h, 1)  # unconfirmed: rolled back to the image the erase would have destroyed
    assert h.drive.image.crc32 == images.factory.crc32


def test_a_rolled_back_trial_is_forgotten(images) -> None:
    flash = Flash()
    h = drive(flash, images)
    deploy(h, images.data("signed"))
    resets(h, 1)  # rolled back
    record = read_boot_record(flash)[0]
    assert record.active_slot == 0 and not record.verified(1)
    flash.data[SLOT_BASE[0] + 100] ^= 0xFF
    with pytest.raises(NoBootableImage):  # the rolled-back image is no fallback
        boot(flash, (1, 1))


@pytest.mark.parametrize("kind", ["other key", "unsigned", "lower counter"])
def test_a_refused_flash_leaves_the_drive_locked(images, kind: str) -> None:
    """The review's second attack: after a refused check the next tester, in the same
    session or after a session change to it, can neither erase nor download nor write, and is
    never offered the all-zero "already unlocked" seed."""
    flash = Flash()
    h = drive(flash, images)
    assert deploy(h, images.data(kind), reset=False)["check"][:2] == b"\x7f\x31"
    written = flash.bytes_written
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    assert h.uds(b"\x10\x02")[0] == 0x50  # to the same session
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    seed = h.uds(b"\x27\x01")
    assert seed[:2] == b"\x67\x01" and seed[2:] != bytes(uds.SEED_SIZE)
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    assert flash.bytes_written == written


def test_an_unlock_ends_with_the_check_the_session_change_and_the_next_seed(images) -> None:
    flash = Flash()
    h = drive(flash, images)
    assert deploy(h, images.data("signed"), reset=False)["check"][4] == CheckStatus.OK
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))  # ended by the check
    h.unlock(b"\x10\x02")
    assert h.uds(b"\x10\x02")[0] == 0x50  # the same session again: locked
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    h.unlock(b"\x10\x02")
    assert h.uds(b"\x27\x01")[:2] == b"\x67\x01"  # someone else asks for a seed: locked
    assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
    did = struct.pack(">H", uds.parameter_did("kp_q23"))
    write_kp = b"\x2e" + did + struct.pack(">i", h.drive.image.coefficients.kp_q23 + 1)
    h.unlock(b"\x10\x03")
    assert h.uds(write_kp) == b"\x6e" + did
    assert h.uds(b"\x10\x03")[0] == 0x50
    assert h.uds(write_kp) == bytes((0x7F, 0x2E, Nrc.SECURITY_ACCESS_DENIED))


def test_the_security_floor_is_kept_in_flash_and_enforced_at_boot(images) -> None:
    """The highest confirmed counter is the floor: after the new image is confirmed, the old
    one (counter 2) is below it and boots no more, not even as a fallback, and a download of
    counter 2 is refused although a lower image could be running."""
    flash = Flash()
    h = drive(flash, images)
    assert read_boot_record(flash)[0].security_floor == 2  # the factory's counter
    deploy(h, images.data("signed"))
    h.net.run(1100)  # confirmed
    assert not h.drive.trial and read_boot_record(flash)[0].security_floor == 3
    restarted = DriveNode(None, DriveConfig(node_id=1), lambda *a: None, flash=flash)
    assert restarted.image.crc32 == images.good.crc32
    flash.data[SLOT_BASE[1] + 100] ^= 0xFF  # the confirmed image rots
    with pytest.raises(NoBootableImage, match="below security floor"):
        boot(flash, (1, 1))
    # a record whose floor is above the running image (as after a permitted downgrade):
    # a download is measured against the floor, not against the running image alone
    flash = Flash()
    h = drive(flash, images)
    record = read_boot_record(flash)[0]
    write_boot_record(flash, replace(record, sequence=record.sequence + 1, security_floor=5))
    assert deploy(h, images.data("signed"), reset=False)["check"] == \
        bytes((0x7F, 0x31, Nrc.SECURITY_COUNTER_TOO_LOW))


def test_a_permitted_downgrade_lowers_the_floor_so_it_keeps_booting(images) -> None:
    lenient = replace(PROVISIONING, allow_lower_security_counter=True)
    flash = Flash()
    h = Harness(images.factory, flash=flash, provisioning=lenient)
    assert deploy(h, images.data("lower counter"))["check"][4] == CheckStatus.OK
    h.net.run(1100)
    assert read_boot_record(flash)[0].security_floor == 1
    resets(h, 1)
    assert h.drive.image.crc32 == images.lower.crc32


# -- the attacks generalised ----------------------------------------------------------------

DOWNLOADS = ("signed", "unsigned", "other key", "lower counter")
OPERATIONS = (*DOWNLOADS, "reset", "power cut", "session change", "wait past S3")


@st.composite
def operations(draw) -> list[tuple[str, int | None, int]]:
    """Up to four (operation, power cut after this many flash bytes or None, session)."""
    return draw(st.lists(st.tuples(st.sampled_from(OPERATIONS),
                                   st.one_of(st.none(), st.integers(0, 25_000)),
                                   st.sampled_from((1, 2, 3))),
                         min_size=1, max_size=4))


def attacker_probe(h: Harness) -> list[bytes | None]:
    """A tester without the key: erase, download, transfer, a parameter write, the SYNC
    watchdog's write, clearing the fault log, a check; as the drive is, after a session
    change, after a seed request, and after a wrong key."""
    did = struct.pack(">H", uds.parameter_did("kp_q23"))
    kp = h.drive.image.coefficients.kp_q23 + 1
    watchdog = b"\x2e" + struct.pack(">HH", uds.Did.WATCHDOG_TICKS, 10_000)
    clear_faults = b"\x31\x01" + struct.pack(">H", uds.Routine.CLEAR_FAULT_LOG)
    tries = [ERASE, b"\x34\x00\x44" + struct.pack(">II", SLOT_BASE[1], 1024),
             b"\x36\x01" + bytes(1024), b"\x2e" + did + struct.pack(">i", kp), watchdog,
             clear_faults, CHECK]
    answers = [h.uds(r) for r in tries]
    for session in (b"\x10\x02", b"\x10\x03"):
        h.uds(session)
        answers += [h.uds(r) for r in tries]
        h.uds(b"\x27\x01")
        answers += [h.uds(r) for r in tries]
        seed = h.uds(b"\x27\x01")[2:]
        wrong = bytes(b ^ 0x5A for b in uds.security_key(seed, ACCESS_SECRET))
        h.uds(b"\x27\x02" + wrong)
        answers += [h.uds(r) for r in tries]
    return answers


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(ops=operations())
@example(ops=[("signed", None, 1), ("signed", 0, 1), ("signed", None, 1)])  # a cut boots the
# armed trial; the next download finds the confirmed image in the only slot it could erase
def test_any_sequence_runs_only_verified_images_and_no_keyless_tester_writes(
        images, ops) -> None:
    flash = Flash()
    h = drive(flash, images)

    def power_up() -> Harness:
        flash.power_cut_after(None)
        return drive(flash, images)

    for name, cut, session in ops:
        if name in DOWNLOADS and h.drive.trial:
            # the slot that is not running holds the confirmed image, the trial's rollback
            # target: no tester may erase it, key or not
            h.unlock(b"\x10\x02")
            assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.CONDITIONS_NOT_CORRECT))
        elif name in DOWNLOADS:
            flash.power_cut_after(cut)
            try:
                deploy(h, images.data(name), reset=False)
            except PowerLoss:
                h = power_up()
            flash.power_cut_after(None)
        elif name == "reset":
            resets(h, 1)
        elif name == "power cut":
            h = power_up()
        elif name == "session change":
            h.uds(bytes((0x10, session)))
        else:
            h.net.run(5200)  # S3 passes; a trial image runs its healthy periods
        assert h.drive.image.crc32 in images.trusted, (name, ops)
    written = flash.bytes_written
    kp_before = h.drive.image.coefficients.kp_q23
    answers = attacker_probe(h)
    assert all((a is not None and a[0] == 0x7F) or a == bytes((0x71, 0x01, 0xFF, 0x01,
                                                              CheckStatus.INCOMPLETE))
               for a in answers), answers
    assert flash.bytes_written == written and h.drive.image.coefficients.kp_q23 == kp_before
    for _ in range(2):  # whatever was left armed or on trial: each boot is a trusted image
        resets(h, 1)
        assert h.drive.image.crc32 in images.trusted
    h = power_up()
    assert h.drive.image.crc32 in images.trusted


def test_a_flash_file_is_created_readable_by_its_owner_only(tmp_path: Path) -> None:
    path = tmp_path / "drive.flash"
    Flash(path)
    assert path.stat().st_mode & 0o777 == 0o600


def test_a_refused_programming_step_ends_the_unlock(images) -> None:
    """A tester whose erase, download or transfer is refused and who then walks away leaves
    nothing for the next: the refusal locks the drive."""
    flash = Flash()
    h = drive(flash, images)
    for refused_step in (b"\x34\x00\x44" + struct.pack(">II", SLOT_BASE[1], 64),  # no erase
                         b"\x37",  # no transfer
                         b"\x36\x05" + bytes(8)):  # no download
        h.unlock(b"\x10\x02")
        assert h.uds(refused_step)[0] == 0x7F
        assert h.uds(ERASE) == bytes((0x7F, 0x31, Nrc.SECURITY_ACCESS_DENIED))
