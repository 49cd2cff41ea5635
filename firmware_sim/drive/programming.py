"""The drive's programming services (programming session, security unlocked): erase and
check a slot, request download, transfer data, transfer exit, each image verified
(CRC, layout, values, signature, security counter) before it may be armed for a trial
boot. A part of :class:`firmware_sim.drive.services.UdsServer`, which holds the state."""

from __future__ import annotations

import struct

from firmware_sim.drive import boot as bootmod
from firmware_sim.flash import (
    SLOT_BASE,
    SLOT_SIZE,
    image_digest,
    read_boot_record,
    slot_bytes,
)
from protocol import uds
from protocol.image import (
    ControllerImage,
)
from protocol.signing import SignatureCheck, check_signature
from protocol.uds import Nrc, Routine, RoutineControlType, Session

_CHECK_STATUS = {"truncated": uds.CheckStatus.TRUNCATED, "crc": uds.CheckStatus.CRC,
                 "version": uds.CheckStatus.VERSION,
                 "wrong target": uds.CheckStatus.WRONG_TARGET}
"""CHECK_SLOT's status for each :class:`~firmware_sim.drive.boot.SlotRefusal` code; any other
refusal of the parser is INVALID."""
_SIGNATURE_NRC = {SignatureCheck.UNSIGNED: Nrc.IMAGE_NOT_SIGNED,
                  SignatureCheck.OTHER_KEY: Nrc.UNTRUSTED_KEY,
                  SignatureCheck.INVALID: Nrc.INVALID_SIGNATURE}


class ServiceError(Exception):
    """A request refused with negative response code ``nrc`` (the server answers 0x7F)."""

    def __init__(self, nrc: Nrc) -> None:
        self.nrc = nrc


class ProgrammingServices:
    """The programming half of the UDS server (its state: ``node``, ``session``,
    ``unlocked``, ``download``, ``downloaded``; :class:`~firmware_sim.drive.services.UdsServer`)."""

    def _require_programming(self) -> None:
        if self.node.flash is None:
            raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)
        if self.session != Session.PROGRAMMING:
            raise ServiceError(Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION)
        if not self.unlocked:
            raise ServiceError(Nrc.SECURITY_ACCESS_DENIED)

    def _programming_routine(self, routine: int, control: int, record: bytes) -> bytes:
        self._require_programming()
        if control != RoutineControlType.START or record:
            raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED if record == b"" else
                               Nrc.INCORRECT_LENGTH)
        flash = self.node.flash
        node = self.node
        target = 1 - node.boot_slot  # never the slot that runs
        if routine == Routine.ERASE_SLOT:
            if node.trial:
                # the other slot holds the confirmed image, the trial's rollback target
                raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)
            self.download = None
            self.downloaded = None
            bootmod.erase_slot(flash, target, node.boot_slot)
            self.erased_slot = target
            return struct.pack(">BII", target, SLOT_BASE[target], SLOT_SIZE)
        # CHECK_SLOT: one verdict per unlock, whatever it is
        if self.downloaded is None or self.downloaded[0] != target:
            self._relock()
            return bytes((uds.CheckStatus.INCOMPLETE,))
        try:
            return bytes((self._check_and_arm(target),))
        finally:
            self._relock()

    def _check_and_arm(self, target: int) -> uds.CheckStatus:
        """Verify the downloaded slot and, only if it passes every check, arm it for a trial
        boot (its digest goes into the boot record). A CheckStatus for a broken or foreign
        image; ServiceError for one that is not authentic."""
        flash = self.node.flash
        image = bootmod.parse_slot(flash, target, self.node.identity)
        if isinstance(image, bootmod.SlotRefusal):
            return _CHECK_STATUS.get(image.code, uds.CheckStatus.INVALID)
        stored = slot_bytes(flash, target)
        if len(stored) != self.downloaded[1]:
            return uds.CheckStatus.INVALID
        self._authenticate(stored, image)
        bootmod.arm_trial(flash, target, self.node.boot_slot, image_digest(stored))
        return uds.CheckStatus.OK

    def _authenticate(self, data: bytes, image: ControllerImage) -> None:
        """After the transfer, before the slot is marked bootable: the image must be signed by
        the provisioned key, and its security counter not below the running image's nor the
        highest ever confirmed (the boot record's floor)."""
        provisioning = self.node.provisioning
        if provisioning is None:  # unreachable while unlocking needs provisioning
            raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)
        verdict = check_signature(data, provisioning.signing_public_key)
        if verdict is not SignatureCheck.VALID:
            raise ServiceError(_SIGNATURE_NRC[verdict])
        record, _ = read_boot_record(self.node.flash)
        floor = max(self.node.image.header.security_counter,
                    record.security_floor if record is not None else 0)
        if image.header.security_counter < floor \
                and not provisioning.allow_lower_security_counter:
            raise ServiceError(Nrc.SECURITY_COUNTER_TOO_LOW)

    def _request_download(self, request: bytes, now_ns: int) -> bytes:
        self._require_programming()
        if len(request) != 11 or request[1] != 0x00 or request[2] != 0x44:
            raise ServiceError(Nrc.INCORRECT_LENGTH if len(request) != 11 else
                               Nrc.REQUEST_OUT_OF_RANGE)
        address, size = struct.unpack(">II", request[3:11])
        if self.erased_slot is None or address != SLOT_BASE[self.erased_slot]:
            raise ServiceError(Nrc.UPLOAD_DOWNLOAD_NOT_ACCEPTED)
        if not 0 < size <= SLOT_SIZE:
            raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
        self.download = {"slot": self.erased_slot, "address": address, "size": size,
                         "received": 0, "counter": 0}
        self.erased_slot = None  # one download per erase: flash cannot be rewritten in place
        return b"\x74\x20" + struct.pack(">H", uds.TRANSFER_BLOCK + 2)

    def _transfer_data(self, request: bytes, now_ns: int) -> bytes:
        self._require_programming()
        d = self.download
        if d is None:
            raise ServiceError(Nrc.REQUEST_SEQUENCE_ERROR)
        if len(request) < 3 or len(request) > uds.TRANSFER_BLOCK + 2:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        counter, data = request[1], request[2:]
        if counter == d["counter"] and d["received"]:
            return b"\x76" + bytes((counter,))  # a repeated block: already written
        if counter != (d["counter"] + 1) & 0xFF:
            raise ServiceError(Nrc.WRONG_BLOCK_SEQUENCE_COUNTER)
        if d["received"] + len(data) > d["size"] or (d["received"] + len(data) < d["size"]
                                                      and len(data) != uds.TRANSFER_BLOCK):
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        self.node.flash.program(d["address"] + d["received"], data)
        d["received"] += len(data)
        d["counter"] = counter
        return b"\x76" + bytes((counter,))

    def _transfer_exit(self, request: bytes, now_ns: int) -> bytes:
        self._require_programming()
        d = self.download
        if d is None or d["received"] != d["size"]:
            raise ServiceError(Nrc.REQUEST_SEQUENCE_ERROR)
        if len(request) != 1:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        self.downloaded = (d["slot"], d["size"])
        self.download = None
        return b"\x77"

