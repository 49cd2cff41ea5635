"""``fcpid flash``: deploy a controller image to a drive over CAN (udsoncan), verified,
atomic and reversible: unlock with the drive's access secret, erase the inactive slot,
download the signed image, have the drive check it (CRCs, target, signature, security counter),
reset into a trial boot, and read back the running image's CRC."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from typing import Any

from udsoncan import MemoryLocation

from host.client import DriveClient, DriveError
from protocol.frames import DriveState
from protocol.image import FORMAT_VERSION, parse_image
from protocol.uds import IMAGE_REFUSALS, PARAMETER_NAMES, CheckStatus, Did, Nrc, Routine, Session

SLOT_NAMES = ("A", "B")


class ImageRefused(DriveError):  # noqa: N818 - the drive's verdict, not a fault of the tool
    """The drive took the whole transfer and refused the image; it runs what it ran."""


def unlock_for_programming(client: DriveClient) -> None:
    """SecurityAccess with the drive's access secret (HMAC seed/key), in plain words when the
    drive says no: these are not its keys, or it is locked out after wrong keys."""
    try:
        client.unlock()
    except DriveError as exc:
        reasons = {
            Nrc.INVALID_KEY: "the drive refused the key: these are not this drive's keys",
            Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS: "the drive refused the key and now locks "
                                             "security access for 10 s (too many wrong keys)",
            Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED: "the drive's security access is locked "
                                                 "after wrong keys: try again in 10 s",
            Nrc.CONDITIONS_NOT_CORRECT: "the drive is not provisioned with keys "
                                        "(fcpid sim --provision DIR)",
        }
        if exc.nrc in reasons:
            raise DriveError(f"{reasons[exc.nrc]} (NRC 0x{exc.nrc:02x})", exc.nrc) from None
        raise


def check_downloaded_slot(client: DriveClient) -> None:
    """Have the drive verify the slot it received: a CheckStatus for a broken or foreign image,
    a negative response for an image that is not authentic (:data:`IMAGE_REFUSALS`)."""
    try:
        checked = client._call(client.uds.start_routine, Routine.CHECK_SLOT)
    except DriveError as exc:
        if exc.nrc in IMAGE_REFUSALS:
            raise ImageRefused(f"the drive refused the image: {IMAGE_REFUSALS[Nrc(exc.nrc)]} "
                               f"(NRC 0x{exc.nrc:02x}); it keeps running its image",
                               exc.nrc) from None
        raise
    status = CheckStatus(checked.service_data.routine_status_record[0])
    if status != CheckStatus.OK:
        raise ImageRefused(f"the drive refused the downloaded image: {status.name}")


def check_compatible(client: DriveClient, image_bytes: bytes) -> dict[str, Any]:
    """What the drive would say to this image, without writing anything."""
    image = parse_image(image_bytes)
    hw = struct.unpack(">H", client.read(Did.HARDWARE_ID))[0]
    version = struct.unpack(">H", client.read(Did.IMAGE_FORMAT_VERSION))[0]
    node = client.read(Did.NODE_ID)[0]
    problems = []
    if image.header.hardware_id != hw:
        problems.append(f"image is for hardware {image.header.hardware_id}, drive is {hw}")
    if image.header.axis_id != node:
        problems.append(f"image is for axis {image.header.axis_id}, drive is node {node}")
    if image.header.format_version != version or version != FORMAT_VERSION:
        problems.append(f"image format {image.header.format_version}, drive runs {version}")
    return {"compatible": not problems, "problems": problems, "bytes": len(image_bytes),
            "crc32": f"0x{image.crc32:08x}"}


def flash_image(client: DriveClient, image_bytes: bytes,
                progress: Callable[[int, int], None] | None = None,
                reset_timeout_s: float = 10.0) -> dict[str, Any]:
    """Deploy ``image_bytes``; returns bytes, seconds, bytes_per_s, crc32, slot, trial.
    Whatever fails after the programming session was entered, the drive is taken back to the
    default session (which locks it) before the error goes on."""
    image = parse_image(image_bytes)  # never send what the drive would refuse
    compat = check_compatible(client, image_bytes)
    if not compat["compatible"]:  # what the drive's check would refuse: nothing is sent
        raise ImageRefused("the drive would refuse the image: " + "; ".join(compat["problems"]))
    start = time.monotonic()
    client.enter_session(Session.PROGRAMMING)
    try:
        slot, transfer_s = _download(client, image_bytes, progress)
    except BaseException:
        client.leave_session()  # now, not at the drive's S3 timeout
        raise
    with client.reader.lock:
        heartbeats = client.reader.counts["HEARTBEAT"]
    client.reset_drive()
    deadline = time.monotonic() + reset_timeout_s
    while True:  # the rebooted drive announces itself with a heartbeat
        with client.reader.lock:
            if client.reader.counts["HEARTBEAT"] > heartbeats:
                break
        client.check_link()
        if time.monotonic() > deadline:
            raise DriveError("no heartbeat from the drive after the reset")
        time.sleep(0.01)
    running = struct.unpack(">I", client.read(Did.ACTIVE_IMAGE_CRC))[0]
    version = struct.unpack(">H", client.read(Did.IMAGE_FORMAT_VERSION))[0]
    boot_slot, trial = client.read(Did.BOOT_STATE)
    if running != image.crc32:
        raise DriveError(f"after reset the drive runs 0x{running or 0:08x}, "
                         f"not the new image 0x{image.crc32:08x}")
    seconds = time.monotonic() - start
    return {"bytes": len(image_bytes), "seconds": seconds,
            "bytes_per_s": len(image_bytes) / transfer_s if transfer_s > 0 else None,
            "transfer_seconds": transfer_s, "crc32": f"0x{image.crc32:08x}",
            "slot": SLOT_NAMES[boot_slot], "written_slot": SLOT_NAMES[slot],
            "trial": bool(trial), "format_version": version}


def _download(client: DriveClient, image_bytes: bytes,
              progress: Callable[[int, int], None] | None) -> tuple[int, float]:
    """In the programming session: unlock, erase the inactive slot, transfer, have the drive
    check it. Returns (slot written, transfer seconds)."""
    unlock_for_programming(client)
    erased = client._call(client.uds.start_routine, Routine.ERASE_SLOT)
    slot, address, _size = struct.unpack(">BII", erased.service_data.routine_status_record)
    response = client._call(client.uds.request_download,
                            MemoryLocation(address, len(image_bytes), 32, 32))
    block = response.service_data.max_length - 2
    counter = 0
    sent = 0
    transfer_start = time.monotonic()
    while sent < len(image_bytes):
        counter = (counter + 1) & 0xFF
        chunk = image_bytes[sent:sent + block]
        client._call(client.uds.transfer_data, counter, chunk)
        sent += len(chunk)
        if progress:
            progress(sent, len(image_bytes))
    transfer_s = time.monotonic() - transfer_start
    client._call(client.uds.request_transfer_exit)
    check_downloaded_slot(client)
    return slot, transfer_s


CONFIRM_TIMEOUT_S = 30.0
"""How long :func:`await_confirmation` waits, wall time. The drive confirms a trial image
after 1000 healthy periods (1 s of drive time); a host-paced simulation may run slower."""
CONFIRM_POLL_S = 0.05


def await_confirmation(client: DriveClient, flashed: dict[str, Any],
                       timeout_s: float = CONFIRM_TIMEOUT_S) -> dict[str, Any]:
    """After :func:`flash_image`: wait until the drive has confirmed the trial image (it then
    boots it on every reset) or rolled back, and say which. Returns ``flashed`` with
    ``state`` ("confirmed", "rolled back" or "faulted on trial"), ``trial`` and
    ``confirm_seconds``; :class:`DriveError` if neither happened within ``timeout_s``.

    A host that leaves before the confirmation may leave the drive on trial: a reset then
    rolls back (and a simulation in virtual time pauses as the last host goes)."""
    start = time.monotonic()
    expected = int(flashed["crc32"], 16)
    while True:
        running = struct.unpack(">I", client.read(Did.ACTIVE_IMAGE_CRC))[0]
        slot, trial = client.read(Did.BOOT_STATE)
        if running != expected:
            state = "rolled back"
        elif not trial:
            state = "confirmed"
        elif client.state() == DriveState.FAULT:
            state = "faulted on trial"  # never confirmed: the next reset rolls back
        else:
            state = None
        if state is not None:
            return {**flashed, "state": state, "trial": bool(trial),
                    "slot": SLOT_NAMES[slot], "running_crc32": f"0x{running:08x}",
                    "confirm_seconds": time.monotonic() - start}
        if time.monotonic() - start > timeout_s:
            raise DriveError(f"the drive runs the new image on trial and did not confirm it "
                             f"within {timeout_s:g} s")
        time.sleep(CONFIRM_POLL_S)


def running_image_report(client: DriveClient) -> dict[str, Any]:
    """What ``fcpid image read`` reports of the image a drive runs: its header (SI units),
    CRC, boot slot and trial state, every raw parameter, and how fast the drive answered the
    services these readings took (ms)."""
    header = client.image_header()
    identity = client.identity()
    parameters = {name: client.read_parameter(name) for name in PARAMETER_NAMES}
    slot, trial = client.read(Did.BOOT_STATE)
    latencies = client.service_latencies_s
    return {"format_version": header.format_version, "crc32": identity["image_crc32"],
            "hardware_id": header.hardware_id, "axis_id": header.axis_id,
            "period_s": header.period_ns * 1e-9, "speed_fs_rad_s": header.speed_fs_urad_s * 1e-6,
            "torque_fs_nm": header.torque_fs_unm * 1e-6,
            "security_counter": header.security_counter, "slot": SLOT_NAMES[slot],
            "trial": bool(trial), "raw": parameters,
            "services": {"requests": len(latencies), "max_ms": 1e3 * max(latencies),
                         "mean_ms": 1e3 * sum(latencies) / len(latencies)}}
