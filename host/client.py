"""The drive client: the services with udsoncan over can-isotp on a python-can bus
(:class:`DriveClient`), and whether that bus still works (:class:`BusLink`). The bus itself
comes from :func:`host.bus.open_bus`; the cyclic frames are read by
:class:`host.cyclic.CyclicReader`."""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable

import can
import isotp
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import BaseConnection

from host.cyclic import CyclicReader
from protocol import frames as fr
from protocol import uds
from protocol.frames import Controlword, DriveState, Function
from protocol.image import HEADER_SIZE, ImageHeader, parse_header
from protocol.uds import Did, Routine, SegmentSpec, encode_segments

# udsoncan and can-isotp log every timeout and failure they raise; the raised error is what the
# user sees (one line, DriveError), so their log records would only repeat it
for _name in ("UdsClient", "isotp", "Connection"):
    logging.getLogger(_name).setLevel(logging.CRITICAL)


class BusLinkError(RuntimeError):
    """The bus stopped working under us: the socketcand server closed the connection, the
    interface went down."""


class BusLink(can.Listener):
    """Whether the bus still works. python-can's notifier gives every listener the error its
    receive thread met; ``on_lost`` callbacks then run in a thread of their own (the one that
    noticed may be one they wait for)."""

    def __init__(self) -> None:
        self.error: str | None = None
        self.on_lost: list[Callable[[], None]] = []

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        if self.error is None:
            self.error = str(exc) or type(exc).__name__
            for callback in self.on_lost:
                threading.Thread(target=callback, daemon=True, name="bus-lost").start()

    def check(self) -> None:
        """Raise :class:`BusLinkError` once the bus has failed."""
        if self.error is not None:
            raise BusLinkError(f"lost the CAN bus: {self.error}")

    def check_as_drive_error(self) -> None:
        if self.error is not None:
            raise DriveError(f"lost the CAN bus: {self.error}")


class DriveError(RuntimeError):
    """A service request was refused or timed out; ``nrc`` is the negative response code of
    a refusal (None otherwise)."""

    def __init__(self, message: str, nrc: int | None = None) -> None:
        super().__init__(message)
        self.nrc = nrc


class _RawCodec(udsoncan.DidCodec):
    """DID values as raw bytes of any length."""

    def encode(self, value: bytes) -> bytes:  # type: ignore[override]
        return bytes(value)

    def decode(self, payload: bytes) -> bytes:  # type: ignore[override]
        return bytes(payload)

    def __len__(self) -> int:
        raise udsoncan.DidCodec.ReadAllRemainingData


ISO_TP_RX_TIMEOUT_MS = 1000
"""ISO 15765-2's N_Bs and N_Cr (ms): the floor of the client's transport receive timeouts."""
LINK_POLL_S = 0.05
"""A service waiting for its answer looks at the bus this often: a bus that failed ends the
wait at once, not after the request's timeout."""


class IsoTpConnection(BaseConnection):
    """udsoncan's connection over a can-isotp transport layer, as udsoncan's own
    ``PythonIsoTpConnection``, but it waits for an answer in slices of :data:`LINK_POLL_S` and
    gives up as soon as ``link`` reports the bus lost (a blocked send is released by
    :meth:`abort`)."""

    def __init__(self, layer: isotp.TransportLayer, link: BusLink) -> None:
        super().__init__("fcpid")
        self.layer = layer
        self.link = link
        self.opened = False

    def open(self) -> IsoTpConnection:
        self.layer.start()
        self.opened = True
        return self

    def __enter__(self) -> IsoTpConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def is_open(self) -> bool:
        return self.opened

    def close(self) -> None:
        self.layer.stop()
        self.opened = False

    def abort(self) -> None:
        """End a blocked send now (it raises BlockingSendFailure); safe from any thread."""
        if self.opened:
            self.layer.stop_sending()

    def specific_send(self, payload: bytes, timeout: float | None = None) -> None:
        self.link.check()
        try:
            self.layer.send(payload, send_timeout=timeout)
        except isotp.errors.BlockingSendFailure:
            self.link.check()  # a send that failed because the bus went is that news
            raise

    def specific_wait_frame(self, timeout: float | None = None) -> bytes | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self.link.check()
            left = LINK_POLL_S if deadline is None else min(LINK_POLL_S,
                                                            deadline - time.monotonic())
            frame = self.layer.recv(block=True, timeout=max(left, 0.0))
            if frame is not None:
                return bytes(frame)
            if deadline is not None and time.monotonic() >= deadline:
                raise udsoncan.exceptions.TimeoutException(
                    f"no ISO-TP frame within {timeout:.3f} s")

    def empty_rxqueue(self) -> None:
        self.layer.stop_receiving()
        self.layer.clear_rx_queue()

    def empty_txqueue(self) -> None:
        self.layer.stop_sending()
        self.layer.clear_tx_queue()


FIRST_CONTACT_ATTEMPTS = 2
"""Tries of a client's first service exchange. A drive that has just started, or a bus just
joined, can let the very first request go unanswered (seen once in a full test run, a fresh
``fcpid sim`` in virtual time and ``fcpid image read`` at once); every later exchange gets
one try and its timeout."""


class _NoAnswerError(Exception):
    """A service exchange timed out (turned into DriveError by DriveClient._call)."""


class DriveClient:
    """Services and setpoints of one drive node over a python-can bus."""

    def __init__(self, bus: can.BusABC, node_id: int = 1,
                 access_secret: bytes | None = None, timeout_s: float = 2.0) -> None:
        """``access_secret``: the drive's security-access secret (``host.keys``); without
        it everything but the services that need security access works."""
        self.bus = bus
        self.node_id = node_id
        self.access_secret = access_secret
        self.reader = CyclicReader(node_id)
        self.link = BusLink()
        self.notifier = can.Notifier(bus, [self.reader, self.link], timeout=0.05)
        address = isotp.Address(isotp.AddressingMode.Normal_11bits,
                                txid=fr.can_id(Function.SERVICE_REQUEST, node_id),
                                rxid=fr.can_id(Function.SERVICE_RESPONSE, node_id))
        # Blocking sends: P2 starts when a long request (a 1 KiB transfer block) has left.
        # The receive timeouts N_Bs/N_Cr follow the caller's timeout (never below ISO
        # 15765-2's 1 s): a caller that tolerates a slow drive must not lose a multi-frame
        # response to the transport's shorter default.
        n_ms = max(ISO_TP_RX_TIMEOUT_MS, round(timeout_s * 1000))
        self.stack = isotp.NotifierBasedCanStack(
            bus, self.notifier, address=address,
            params={"blocking_send": True, "rx_flowcontrol_timeout": n_ms,
                    "rx_consecutive_frame_timeout": n_ms})
        self.stack.txfn = self._guarded(self.stack.txfn)
        self.connection = IsoTpConnection(self.stack, self.link)
        self.link.on_lost.append(self.connection.abort)
        self.service_latencies_s: list[float] = []
        """Wall time of every service exchange so far (request sent to answer read)."""
        config = dict(udsoncan.configs.default_client_config)
        config.update({
            "data_identifiers": {"default": _RawCodec},
            "security_algo": lambda level, seed, params: uds.security_key(
                seed, self._require_secret()),
            "request_timeout": timeout_s, "p2_timeout": timeout_s, "p2_star_timeout": timeout_s,
            "use_server_timing": False,  # over a host-paced bus, the client's timeouts rule
            "exception_on_negative_response": True, "exception_on_invalid_response": True,
            "exception_on_unexpected_response": True,
        })
        self.uds = Client(self.connection, config=config)
        self.uds.open()
        self.session = uds.Session.DEFAULT
        """The diagnostic session this client last put the drive in: :meth:`close` takes a
        drive it left in another one back to the default session, which locks security
        access, so no unlock outlives the tool that made it."""

    def _guarded(self, transmit: Callable[[isotp.CanMessage], None]
                 ) -> Callable[[isotp.CanMessage], None]:
        """can-isotp's transmit, which runs in its own thread: an exception there would kill
        that thread with a traceback, so a failing bus is reported to :attr:`link` instead."""
        def send(msg: isotp.CanMessage) -> None:
            try:
                transmit(msg)
            except (can.CanError, OSError) as exc:
                self.link.on_error(exc)
        return send

    def close(self) -> None:
        try:
            self.leave_session()
        finally:
            try:
                self.uds.close()
            finally:
                self.notifier.stop()

    def enter_session(self, session: uds.Session) -> None:
        """DiagnosticSessionControl (the drive locks security access at every change)."""
        self._call(self.uds.change_session, session)
        self.session = session

    def leave_session(self) -> None:
        """Back to the default session if this client left the drive in another one, so what
        it unlocked is locked again; best effort (a drive that is gone is already locked by
        its S3 timeout or its restart), one try, never raises."""
        if self.session == uds.Session.DEFAULT:
            return
        self.session = uds.Session.DEFAULT
        if self.link.error is not None:
            return
        try:
            self._exchange(self.uds.change_session, uds.Session.DEFAULT)
        except (DriveError, _NoAnswerError):
            pass

    def reset_drive(self) -> None:
        """ECUReset (hard): the drive answers, then boots again into the default session."""
        self._call(self.uds.ecu_reset, 1)
        self.session = uds.Session.DEFAULT

    def __enter__(self) -> DriveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, fn: Callable, *args: object):
        """One service exchange; every way it can fail is a one-line :class:`DriveError`. The
        first exchange is tried FIRST_CONTACT_ATTEMPTS times before it counts as no answer."""
        retries = 0 if self.service_latencies_s else FIRST_CONTACT_ATTEMPTS - 1
        for _ in range(retries):
            try:
                return self._exchange(fn, *args)
            except _NoAnswerError:
                pass
        try:
            return self._exchange(fn, *args)
        except _NoAnswerError:
            raise DriveError(f"drive {self.node_id} did not answer (timeout)") from None

    def _exchange(self, fn: Callable, *args: object):
        start = time.monotonic()
        try:
            result = fn(*args)
        except udsoncan.exceptions.NegativeResponseException as exc:
            raise DriveError(f"drive {self.node_id} refused: {exc.response.code_name} "
                             f"(NRC 0x{exc.response.code:02x})", exc.response.code) from None
        except BusLinkError as exc:
            raise DriveError(str(exc)) from None
        except udsoncan.exceptions.TimeoutException:
            self.link.check_as_drive_error()
            raise _NoAnswerError from None
        except isotp.errors.BlockingSendFailure:
            self.link.check_as_drive_error()
            raise DriveError(f"drive {self.node_id} stopped answering in the middle of a "
                             "request (no ISO-TP flow control)") from None
        except (udsoncan.exceptions.InvalidResponseException,
                udsoncan.exceptions.UnexpectedResponseException) as exc:
            raise DriveError(f"drive {self.node_id} gave an invalid answer: {exc}") from None
        except can.CanError as exc:
            raise DriveError(f"CAN bus error: {exc}") from None
        self.service_latencies_s.append(time.monotonic() - start)
        return result

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """One cyclic frame from the host (setpoint, rig control); DriveError if the bus
        fails."""
        self.link.check_as_drive_error()
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                      is_extended_id=False))
        except (can.CanError, OSError) as exc:
            raise DriveError(f"CAN bus error: {exc}") from None

    def check_link(self) -> None:
        """DriveError once the bus has failed (for waits that send nothing)."""
        self.link.check_as_drive_error()

    # -- services ------------------------------------------------------------------------
    def read(self, did: int) -> bytes:
        response = self._call(self.uds.read_data_by_identifier, did)
        return response.service_data.values[did]

    def write(self, did: int, value: bytes) -> None:
        self._call(self.uds.write_data_by_identifier, did, value)

    def read_parameter(self, name: str) -> int:
        return struct.unpack(">i", self.read(uds.parameter_did(name)))[0]

    def write_parameter(self, name: str, value: int) -> None:
        self.write(uds.parameter_did(name), struct.pack(">i", value))

    def image_header(self) -> ImageHeader:
        data = self.read(Did.IMAGE_HEADER)
        if len(data) != HEADER_SIZE:
            raise DriveError(f"image header is {len(data)} bytes")
        return parse_header(data)

    def identity(self) -> dict[str, object]:
        return {
            "firmware_version": self.read(Did.FIRMWARE_VERSION).decode(errors="replace"),
            "serial_number": self.read(Did.SERIAL_NUMBER).decode(errors="replace"),
            "hardware_id": struct.unpack(">H", self.read(Did.HARDWARE_ID))[0],
            "node_id": self.read(Did.NODE_ID)[0],
            "image_crc32": f"0x{struct.unpack('>I', self.read(Did.ACTIVE_IMAGE_CRC))[0]:08x}",
        }

    def tick_counters(self) -> dict[str, int]:
        c = uds.TickCounters.parse(self.read(Did.TICK_COUNTERS))
        return {"ticks": c.ticks, "missed_sensor": c.missed_sensor, "missed_sync": c.missed_sync}

    def frame_counters(self) -> dict[str, int]:
        c = uds.FrameCounters.parse(self.read(Did.FRAME_COUNTERS))
        return {k: c[k] for k in ("received", "rejected_length", "rejected_id",
                                  "rejected_service", "isotp_errors")}

    def _require_secret(self) -> bytes:
        if self.access_secret is None:
            raise DriveError(f"drive {self.node_id} needs security access: give its keys "
                             "(--keys DIR or FCPID_KEYS=DIR)")
        return self.access_secret

    def unlock(self) -> None:
        """SecurityAccess level 1 with the access secret (DriveError when refused)."""
        self._require_secret()
        self._call(self.uds.unlock_security_access, 1)

    def extended_session(self, unlock: bool = False) -> None:
        self.enter_session(uds.Session.EXTENDED)
        if unlock:
            self.unlock()

    def run_sequence(self, segments: list[SegmentSpec]) -> None:
        self._call(self.uds.start_routine, Routine.SEQUENCER, encode_segments(segments))

    def arm_sequence(self, start_sync_tick: int, segments: list[SegmentSpec]) -> None:
        """Arm ``segments`` to start on SYNC ``start_sync_tick``; DriveError if refused (NRC
        0x31: that SYNC is already past or too far ahead)."""
        self._call(self.uds.start_routine, Routine.SEQUENCER_AT,
                   uds.encode_armed_segments(start_sync_tick, segments))

    def rig_control(self, at_sync_tick: int, seed: int, friction_scale: float,
                    flags: int) -> None:
        """Send the emulator's RIG_CONTROL frame for this axis (test rig only)."""
        scale = round(friction_scale / fr.FRICTION_SCALE_LSB)
        if not 1 <= scale <= 0xFFFF:
            raise ValueError(f"friction scale {friction_scale} outside 1e-4..6.55")
        self.send_frame(fr.can_id(Function.RIG_CONTROL, self.node_id),
                        fr.RIG_CONTROL.encode(at_sync_tick & 0xFFFF, seed & 0xFFFF, scale,
                                              flags, 0))

    def stop_sequence(self) -> None:
        self._call(self.uds.stop_routine, Routine.SEQUENCER)

    def sequence_results(self) -> dict[str, int]:
        response = self._call(self.uds.get_routine_result, Routine.SEQUENCER)
        r = uds.SequencerResults.parse(response.service_data.routine_status_record)
        return {k: r[k] for k in ("state", "segment", "segments", "ticks_run", "first_tick")}

    # -- cyclic --------------------------------------------------------------------------
    def setpoint(self, controlword: int, mode: int = 0, value: int = 0) -> None:
        self.send_frame(fr.can_id(Function.SETPOINT, self.node_id),
                        fr.SETPOINT.encode(controlword, mode, 0, value))

    def state(self) -> DriveState:
        value = self.read(Did.DRIVE_STATE)[0]
        if not fr.is_member(DriveState, value):
            raise DriveError(f"the drive reports state {value}, which the protocol does not "
                             "define")
        return DriveState(value)

    def wait_state(self, state: DriveState, timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.state() != state:
            if time.monotonic() > deadline:
                raise DriveError(f"drive {self.node_id} did not reach {state.name}")
            time.sleep(0.005)

    def enable(self, mode: int = 0, value: int = 0) -> None:
        """Walk the CiA 402 state machine to operation enabled (needs SYNC running)."""
        for cw, state in fr.ENABLE_SEQUENCE:
            self.setpoint(cw, mode, value)
            self.wait_state(state)

    def disable(self) -> None:
        self.setpoint(Controlword.DISABLE_VOLTAGE)
