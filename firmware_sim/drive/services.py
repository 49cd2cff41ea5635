"""The drive's UDS server: sessions, security access, data identifiers, routines, reset.

Every request gets a positive response or a negative response with a specific code; nothing
raises out of :meth:`UdsServer.handle`. Runs beside the tick: it only reads and writes node
state between ticks. It knows the drive only as :class:`DriveServicesHost`, what it reads and
changes of it: the node imports the services, never the other way round.
"""

from __future__ import annotations

import hmac
import struct
from dataclasses import replace
from typing import Protocol

from construct import ConstructError

from firmware_sim.drive.config import Counters, DriveConfig
from firmware_sim.drive.programming import ProgrammingServices, ServiceError
from firmware_sim.drive.sequencer import Sequencer, Step
from firmware_sim.engines import TickEngine
from firmware_sim.flash import (
    BootRecordExhaustedError,
    Flash,
    Provisioning,
)
from protocol import uds
from protocol.frames import TELEMETRY_ALL, DriveState, SequencerState
from protocol.image import (
    FORMAT_VERSION,
    HEADER_SIZE,
    ControllerImage,
    ImageValueError,
    validate_coefficients,
    validate_observer,
)
from protocol.isotp import IsoTpEndpoint
from protocol.modes import ControlMode
from protocol.uds import Did, Nrc, Routine, RoutineControlType, Service, Session


class DriveServicesHost(Protocol):
    """What the UDS server reads and changes of the drive it serves, and nothing more
    (:class:`firmware_sim.drive.node.DriveNode` is one; tests/firmware_sim checks that the
    list is exactly what this module uses)."""

    config: DriveConfig
    """Serial number, firmware version, encoder resolution, the security-access seed source."""
    counters: Counters
    """Read by the counter and fault-log DIDs; rejected requests are counted into it."""
    node_id: int
    state: DriveState
    """Programming, parameter writes and sequences are refused in some states."""
    image: ControllerImage
    """The running image: read by DIDs, replaced (with new coefficients) by parameter writes."""
    controller: TickEngine
    """Its integrated angle (``theta``) survives a parameter write and anchors a sequence."""
    sequencer: Sequencer
    isotp: IsoTpEndpoint
    flash: Flash | None
    """None: a drive without flash, which refuses the programming services."""
    provisioning: Provisioning | None
    boot_slot: int
    trial: bool
    sync_tick: int
    """The last SYNC's tick number (an armed sequence starts at one)."""
    watchdog_ticks: int
    telemetry_divider: int
    telemetry_mask: int
    motion_threshold_q31: int
    """Stop-on-motion threshold, speed Q31."""

    @property
    def identity(self) -> tuple[int, int]:
        """(hardware id, axis id) an image must carry to boot on the drive."""

    def load_image(self, image: ControllerImage) -> None:
        """Run ``image`` from the next tick on (a fresh controller state)."""

    def reboot(self) -> None:
        """ECUReset: boot again (from flash when there is one) into switch-on disabled."""

    def announce(self) -> None:
        """A heartbeat now: the telemetry schedule changed, paused or resumed."""

    def set_telemetry(self, divider: int | None = None, mask: int | None = None) -> None:
        """A new telemetry schedule, announced at once."""


S3_SERVER_NS = 5_000_000_000
"""A non-default session falls back to default after 5 s without requests (ISO 14229 S3)."""
_DEFAULT_SESSION = Session.DEFAULT  # read every period: see drive/node.py on enum members
MAX_KEY_ATTEMPTS = 3
LOCKOUT_NS = 10_000_000_000
"""After three wrong keys, SecurityAccess is refused for 10 s (brute force is slowed)."""
P2_MS, P2_STAR_10MS = 50, 500
_PROGRAMMING_SERVICES = (Service.REQUEST_DOWNLOAD, Service.TRANSFER_DATA,
                         Service.REQUEST_TRANSFER_EXIT)
_PROGRAMMING_ROUTINES = (Routine.ERASE_SLOT, Routine.CHECK_SLOT)


def _is_programming_request(request: bytes) -> bool:
    """A step of a deployment: the download services, or the erase or check routine."""
    if request[0] in _PROGRAMMING_SERVICES:
        return True
    return (request[0] == Service.ROUTINE_CONTROL and len(request) >= 4
            and (request[2] << 8 | request[3]) in _PROGRAMMING_ROUTINES)


class UdsServer(ProgrammingServices):
    def __init__(self, node: DriveServicesHost) -> None:
        self.node = node
        self.attempts = 0
        self.locked_until_ns = 0
        self.reset()

    def reset(self) -> None:
        self.session = Session.DEFAULT
        self.unlocked = False
        self.seed: bytes | None = None
        self.last_request_ns = 0
        self.pending_reset = False
        self.erased_slot: int | None = None
        self.download: dict | None = None
        self.downloaded: tuple[int, int] | None = None  # (slot, size) of a finished transfer

    # -- dispatch -------------------------------------------------------------------------
    def handle(self, request: bytes, now_ns: int) -> bytes:
        """One request -> its response (b'' when the positive response is suppressed)."""
        self.last_request_ns = now_ns
        if not request:
            self.node.counters.rejected_service += 1
            return b""
        sid = request[0]
        handler = {
            Service.DIAGNOSTIC_SESSION_CONTROL: self._session_control,
            Service.ECU_RESET: self._ecu_reset,
            Service.READ_DATA_BY_IDENTIFIER: self._read,
            Service.SECURITY_ACCESS: self._security,
            Service.WRITE_DATA_BY_IDENTIFIER: self._write,
            Service.ROUTINE_CONTROL: self._routine,
            Service.TESTER_PRESENT: self._tester_present,
            Service.REQUEST_DOWNLOAD: self._request_download,
            Service.TRANSFER_DATA: self._transfer_data,
            Service.REQUEST_TRANSFER_EXIT: self._transfer_exit,
        }.get(sid)
        if handler is None:
            self.node.counters.rejected_service += 1
            return uds.negative_response(sid, Nrc.SERVICE_NOT_SUPPORTED)
        try:
            return handler(request, now_ns)
        except ServiceError as exc:
            nrc = exc.nrc
        except BootRecordExhaustedError:  # a hostile flash: no record update can win
            nrc = Nrc.GENERAL_PROGRAMMING_FAILURE
        except (ConstructError, struct.error, ValueError, IndexError):
            nrc = Nrc.INCORRECT_LENGTH
        self.node.counters.rejected_service += 1
        if _is_programming_request(request):
            # a refused step ends the deployment it belonged to: whoever goes on (the same
            # tester or another node on the bus) starts again from the seed
            self._relock()
        return uds.negative_response(sid, nrc)

    def after_response(self, now_ns: int) -> None:
        """Actions that must follow the response (a reset answers first, then resets)."""
        if self.pending_reset:
            self.node.reboot()

    def poll(self, now_ns: int) -> None:
        if self.session != _DEFAULT_SESSION and now_ns - self.last_request_ns > S3_SERVER_NS:
            self._enter(Session.DEFAULT)
            self._relock()

    def _relock(self) -> None:
        """End what an unlock allowed: security access, the seed on offer, an erased slot
        waiting for its download, a transfer under way and a finished one not yet checked."""
        self.unlocked = False
        self.seed = None
        self.erased_slot = None
        self.download = None
        self.downloaded = None

    def _enter(self, session: Session) -> None:
        """Change the session; entering or leaving programming pauses or resumes telemetry,
        which the node's heartbeat announces at once."""
        programming = (self.session == Session.PROGRAMMING, session == Session.PROGRAMMING)
        self.session = session
        if programming[0] != programming[1]:
            self.node.announce()

    # -- services --------------------------------------------------------------------------
    @staticmethod
    def _sub(request: bytes, length: int | None = None) -> tuple[int, bool]:
        if len(request) < 2 or (length is not None and len(request) != length):
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        return request[1] & 0x7F, bool(request[1] & 0x80)

    def _session_control(self, request: bytes, now_ns: int) -> bytes:
        sub, suppress = self._sub(request, 2)
        if sub not in tuple(Session):
            raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
        if sub == Session.PROGRAMMING and self.node.state in (DriveState.SWITCHED_ON,
                                                                DriveState.OPERATION_ENABLED):
            raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)  # only disabled at zero torque
        self._relock()  # ISO 14229-1: every session transition locks security access
        self._enter(Session(sub))
        if suppress:
            return b""
        return bytes((0x50, sub)) + struct.pack(">HH", P2_MS, P2_STAR_10MS)

    def _ecu_reset(self, request: bytes, now_ns: int) -> bytes:
        sub, suppress = self._sub(request, 2)
        if sub not in tuple(uds.ResetType):
            raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
        self.pending_reset = True
        return b"" if suppress else bytes((0x51, sub))

    def _tester_present(self, request: bytes, now_ns: int) -> bytes:
        sub, suppress = self._sub(request, 2)
        if sub != 0:
            raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
        return b"" if suppress else b"\x7e\x00"

    def _security(self, request: bytes, now_ns: int) -> bytes:
        """Seed/key with a MAC: a fresh random seed per request, answered by exactly one key,
        HMAC-SHA256(access secret, seed) truncated (:func:`protocol.uds.security_key`)."""
        sub, _ = self._sub(request)
        if self.session == Session.DEFAULT:
            raise ServiceError(Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION)
        provisioning = self.node.provisioning
        if sub == 0x01:
            if len(request) != 2:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            if provisioning is None:
                raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)  # no secret: nothing unlocks
            if now_ns < self.locked_until_ns:
                raise ServiceError(Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            # A seed request starts a new unlock, whoever sends it: it locks what was
            # unlocked (never the all-zero "already unlocked" seed, which would hand the
            # unlocked state to any node that asks).
            self._relock()
            self.seed = self.node.config.random_bytes(uds.SEED_SIZE)
            return b"\x67\x01" + self.seed
        if sub == 0x02:
            if len(request) != 2 + uds.KEY_SIZE:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            if now_ns < self.locked_until_ns:
                raise ServiceError(Nrc.REQUIRED_TIME_DELAY_NOT_EXPIRED)
            if self.seed is None or provisioning is None:
                raise ServiceError(Nrc.REQUEST_SEQUENCE_ERROR)
            seed, self.seed = self.seed, None  # one key per seed: a replayed key finds none
            expected = uds.security_key(seed, provisioning.access_secret)
            if not hmac.compare_digest(request[2:], expected):
                self.attempts += 1
                if self.attempts >= MAX_KEY_ATTEMPTS:
                    self.attempts = 0
                    self.locked_until_ns = now_ns + LOCKOUT_NS
                    raise ServiceError(Nrc.EXCEEDED_NUMBER_OF_ATTEMPTS)
                raise ServiceError(Nrc.INVALID_KEY)
            self.attempts = 0
            self.unlocked = True
            return b"\x67\x02"
        raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)

    # -- data identifiers -------------------------------------------------------------------
    def read_did(self, did: int) -> bytes:
        node = self.node
        c = node.counters
        image = node.image
        if did == Did.PART_NUMBER:
            return b"FCPID-AXIS"
        if did == Did.SERIAL_NUMBER:
            return node.config.serial_number.encode()
        if did == Did.HARDWARE_ID:
            return struct.pack(">H", image.header.hardware_id)
        if did == Did.FIRMWARE_VERSION:
            return node.config.firmware_version.encode()
        if did == Did.NODE_ID:
            return bytes((node.node_id,))
        if did == Did.IMAGE_FORMAT_VERSION:
            return struct.pack(">H", FORMAT_VERSION)
        if did == Did.ACTIVE_IMAGE_CRC:
            return struct.pack(">I", image.crc32)
        if did == Did.IMAGE_HEADER:
            return image.to_bytes()[:HEADER_SIZE]
        if did == Did.BOOT_STATE:
            return bytes((node.boot_slot, int(node.trial)))
        if did == Did.FAULT_LOG:
            return b"".join(uds.FaultEntry.build({"code": code, "tick": tick})
                            for code, tick in c.faults)
        if did == Did.FRAME_COUNTERS:
            return uds.FrameCounters.build({
                "received": c.received & 0xFFFFFFFF, "rejected_length": c.rejected_length,
                "rejected_id": c.rejected_id, "rejected_service": c.rejected_service,
                "isotp_errors": node.isotp.errors})
        if did == Did.TICK_COUNTERS:
            return uds.TickCounters.build({"ticks": c.ticks & 0xFFFFFFFF,
                                           "missed_sensor": c.missed_sensor,
                                           "missed_sync": c.missed_sync})
        if did == Did.ENCODER_RESOLUTION:
            return struct.pack(">I", node.config.encoder_counts_per_rev)
        if did == Did.WATCHDOG_TICKS:
            return struct.pack(">H", node.watchdog_ticks)
        if did == Did.TELEMETRY_DIVIDER:
            return struct.pack(">H", node.telemetry_divider)
        if did == Did.MOTION_THRESHOLD:
            return struct.pack(">i", node.motion_threshold_q31)
        if did == Did.TELEMETRY_FRAMES:
            return bytes((node.telemetry_mask,))
        if did == Did.DRIVE_STATE:
            return bytes((int(node.state),))
        name = uds.PARAMETER_BY_DID.get(did)
        if name is not None:
            return struct.pack(">i", self._parameter(name))
        raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)

    def _parameter(self, name: str) -> int:
        c = self.node.image.coefficients
        if "." in name:
            direction, field = name.split(".")
            return getattr(getattr(c, direction), field)
        return getattr(c, name)

    def _read(self, request: bytes, now_ns: int) -> bytes:
        if len(request) < 3 or (len(request) - 1) % 2:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        out = bytearray(b"\x62")
        for i in range(1, len(request), 2):
            did = (request[i] << 8) | request[i + 1]
            out += request[i:i + 2] + self.read_did(did)
        if len(out) > 4095:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        return bytes(out)

    def _write(self, request: bytes, now_ns: int) -> bytes:
        if len(request) < 4:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        did = (request[1] << 8) | request[2]
        data = request[3:]
        node = self.node
        if did in (Did.WATCHDOG_TICKS, Did.TELEMETRY_DIVIDER):
            if len(data) != 2:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            value = struct.unpack(">H", data)[0]
            if did == Did.WATCHDOG_TICKS:
                # how long the drive holds its torque without SYNC: a safety setting, so as
                # guarded as a parameter
                self._require_unlocked_at_rest()
                if not 1 <= value <= 10_000:
                    raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
                node.watchdog_ticks = value
            else:
                node.set_telemetry(divider=value)
            return b"\x6e" + request[1:3]
        if did == Did.TELEMETRY_FRAMES:
            if len(data) != 1:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            if data[0] > TELEMETRY_ALL:
                raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
            node.set_telemetry(mask=data[0])
            return b"\x6e" + request[1:3]
        if did == Did.MOTION_THRESHOLD:
            if len(data) != 4:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            value = struct.unpack(">i", data)[0]
            if value <= 0:
                raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
            node.motion_threshold_q31 = value
            return b"\x6e" + request[1:3]
        name = uds.PARAMETER_BY_DID.get(did)
        if name is None:
            raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
        if len(data) != 4:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        self._require_unlocked_at_rest()
        value = struct.unpack(">i", data)[0]
        self._set_parameter(name, value)
        return b"\x6e" + request[1:3]

    def _require_unlocked_at_rest(self) -> None:
        """What a write of the drive's settings needs: a non-default session, security access,
        and the axis not enabled."""
        if self.session == Session.DEFAULT:
            raise ServiceError(Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION)
        if not self.unlocked:
            raise ServiceError(Nrc.SECURITY_ACCESS_DENIED)
        if self.node.state == DriveState.OPERATION_ENABLED:
            raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)

    def _set_parameter(self, name: str, value: int) -> None:
        image = self.node.image
        c = image.coefficients
        if "." in name:
            direction, field = name.split(".")
            coefficients = replace(c, **{direction: replace(getattr(c, direction),
                                                             **{field: value})})
        else:
            coefficients = replace(c, **{name: value})
        if name in ("lut_points",):
            raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)  # layout, not a tunable
        try:
            validate_coefficients(coefficients, {"stribeck_cw": image.stribeck_cw,
                                                 "stribeck_ccw": image.stribeck_ccw,
                                                 "sigmoid": image.sigmoid,
                                                 "presliding_shape": image.presliding_shape})
            validate_observer(image.observer, coefficients)  # e.g. the flag without a design
            new_image = replace(image, coefficients=coefficients, _encoded=b"")
            new_image.to_bytes()
        except ImageValueError:
            raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE) from None
        theta = self.node.controller.theta
        self.node.load_image(new_image)
        self.node.controller.theta = theta

    # -- routines ---------------------------------------------------------------------------
    def _routine(self, request: bytes, now_ns: int) -> bytes:
        if len(request) < 4:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        control, routine = request[1] & 0x7F, (request[2] << 8) | request[3]
        record = request[4:]
        if control not in tuple(RoutineControlType):
            raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
        head = bytes((0x71, control)) + request[2:4]
        node = self.node
        if routine in (Routine.SEQUENCER, Routine.SEQUENCER_AT):
            seq = node.sequencer
            if control == RoutineControlType.START:
                if routine == Routine.SEQUENCER_AT:
                    if len(record) < 2:
                        raise ServiceError(Nrc.INCORRECT_LENGTH)
                    at_tick = (record[0] << 8) | record[1]
                    record = record[2:]
                steps = self._parse_segments(record)
                if node.state != DriveState.OPERATION_ENABLED:
                    raise ServiceError(Nrc.CONDITIONS_NOT_CORRECT)
                if routine == Routine.SEQUENCER:
                    seq.start(steps, node.controller.theta, node.counters.ticks)
                else:
                    ahead = (at_tick - node.sync_tick) & 0xFFFF
                    if not 1 <= ahead <= uds.ARM_HORIZON_TICKS:
                        raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)  # already past, or too far
                    seq.arm(steps, at_tick)
                return head + bytes((int(seq.state),))
            if record:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            if control == RoutineControlType.STOP:
                seq.abort()
                return head + bytes((int(seq.state),))
            return head + uds.SequencerResults.build({
                "state": int(seq.state), "segment": seq.index, "segments": len(seq.steps),
                "ticks_run": seq.ticks_run & 0xFFFFFFFF,
                "first_tick": seq.first_tick & 0xFFFFFFFF})
        if routine in (Routine.ERASE_SLOT, Routine.CHECK_SLOT):
            return head + self._programming_routine(routine, control, record)
        if routine == Routine.CLEAR_FAULT_LOG:
            if control != RoutineControlType.START:
                raise ServiceError(Nrc.SUB_FUNCTION_NOT_SUPPORTED)
            if record:
                raise ServiceError(Nrc.INCORRECT_LENGTH)
            if self.session == Session.DEFAULT:  # the fault log is evidence: key-guarded
                raise ServiceError(Nrc.SERVICE_NOT_SUPPORTED_IN_SESSION)
            if not self.unlocked:
                raise ServiceError(Nrc.SECURITY_ACCESS_DENIED)
            node.counters.faults.clear()
            return head + b"\x00"
        raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)

    @staticmethod
    def _parse_segments(record: bytes) -> tuple[Step, ...]:
        if not record or len(record) % uds.SEGMENT_SIZE:
            raise ServiceError(Nrc.INCORRECT_LENGTH)
        count = len(record) // uds.SEGMENT_SIZE
        if count > uds.MAX_SEGMENTS:
            raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
        steps = []
        for i in range(count):
            s = uds.Segment.parse(record[i * uds.SEGMENT_SIZE:(i + 1) * uds.SEGMENT_SIZE])
            if s.mode not in tuple(int(m) for m in ControlMode) \
                    or not 1 <= s.duration_ticks <= uds.MAX_SEGMENT_TICKS \
                    or s.flags & ~int(uds.SegmentFlag.STOP_ON_MOTION):
                raise ServiceError(Nrc.REQUEST_OUT_OF_RANGE)
            steps.append(Step(s.mode, s.duration_ticks, s.start, s.end,
                              bool(s.flags & uds.SegmentFlag.STOP_ON_MOTION)))
        return tuple(steps)


__all__ = ["DriveServicesHost", "SequencerState", "UdsServer"]
