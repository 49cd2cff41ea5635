"""Cyclic CAN frames: identifiers, layouts, scalings — one definition each.

Identifiers follow CANopen: ``function code + node id`` (node 1..127), so several axes share a
bus. Every frame is a list of :class:`Field` (name, construct type, scale, unit, meaning); from
that one list come the construct ``Struct`` (the definition), the precompiled ``struct`` codec
used on the hot path (:meth:`FrameSpec.encode`/:meth:`FrameSpec.decode`), the DBC export and the
tables in ``protocol/SPEC.md``. Physical value = raw · scale. Pure: no I/O.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from construct import Construct, Int8ul, Int16sl, Int16ul, Int32sl, Int32ul, Struct

from protocol.modes import ControlMode

NODE_ID_MIN = 1
NODE_ID_MAX = 127


class Function(enum.IntEnum):
    """Per-node function codes: the identifier of node N is code + N. SYNC, which belongs to no
    node, is :data:`SYNC_ID` (the emergency code with node 0, as in CANopen)."""

    EMERGENCY = 0x080
    SENSOR = 0x180
    ACTUATOR = 0x200
    TELEMETRY_A = 0x280
    SETPOINT = 0x300
    TELEMETRY_B = 0x380
    TELEMETRY_C = 0x480
    TELEMETRY_D = 0x500
    SERVICE_RESPONSE = 0x580
    SERVICE_REQUEST = 0x600
    RIG_CONTROL = 0x680
    HEARTBEAT = 0x700
    RIG_TRUTH = 0x780


SYNC_ID = 0x080


def can_id(function: Function, node_id: int) -> int:
    """Identifier of ``function`` for ``node_id`` (1..127)."""
    if not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueError(f"node id {node_id} outside {NODE_ID_MIN}..{NODE_ID_MAX}")
    return int(function) + node_id


_STRUCT_CODES: dict[Construct, str] = {
    Int8ul: "B", Int16ul: "H", Int16sl: "h", Int32ul: "I", Int32sl: "i",
}


@dataclass(frozen=True)
class Field:
    """One field: construct type, scale (physical = raw·scale), unit, meaning."""

    name: str
    kind: Construct
    scale: float = 1.0
    unit: str = ""
    doc: str = ""
    values: type[enum.IntEnum] | None = None
    """The enumeration the raw value is a member of (None: a number). A frame from the bus
    may carry any value: :meth:`FrameSpec.unknown_values` names the fields whose value is
    not a member."""

    @property
    def signed(self) -> bool:
        return self.kind in (Int16sl, Int32sl)

    @property
    def bits(self) -> int:
        return 8 * self.kind.sizeof()

    @property
    def raw_range(self) -> tuple[int, int]:
        if self.signed:
            return -(1 << (self.bits - 1)), (1 << (self.bits - 1)) - 1
        return 0, (1 << self.bits) - 1


HOST_BUS = "host"
"""The bus a real installation has: hosts, drives, the SYNC master."""
RIG_BUS = "rig"
"""The emulator's plant wiring: on a real drive the gyro and the motor are wired to the drive
itself, so these frames exist only in the emulator. With several axes they run on a channel of
their own (the rig bus), with one axis on the host's bus by default."""


class FrameSpec:
    """A cyclic frame: function code, fields, the construct Struct and a struct codec, and
    where it travels: ``buses`` (:data:`HOST_BUS`, :data:`RIG_BUS`) and ``emulator_only``
    (no real drive or host sends or needs it)."""

    def __init__(self, name: str, function: Function | None, fields: tuple[Field, ...],
                 doc: str, sender: str, period: str, buses: tuple[str, ...] = (HOST_BUS,),
                 emulator_only: bool = False) -> None:
        self.name = name
        self.function = function
        self.fields = fields
        self.doc = doc
        self.sender = sender
        self.period = period
        self.buses = buses
        self.emulator_only = emulator_only
        self.struct = Struct(*(f.name / f.kind for f in fields))
        self.length = self.struct.sizeof()
        self._codec = struct.Struct("<" + "".join(_STRUCT_CODES[f.kind] for f in fields))
        assert self._codec.size == self.length
        self.names = tuple(f.name for f in fields)
        self.encode: Callable[..., bytes] = self._codec.pack
        """Raw field values (in order) -> payload; struct.error for out-of-range values. The
        struct's own ``pack``, called directly: every simulated frame is encoded here."""
        self.unpack: Callable[[bytes], tuple[int, ...]] = self._codec.unpack
        """Payload of checked length -> raw field values: the struct's own ``unpack``, for the
        simulated nodes, which check the length as they dispatch (:meth:`decode` checks it)."""

    def decode(self, payload: bytes) -> tuple[int, ...]:
        """Payload -> raw field values; raises FrameError on a wrong length."""
        if len(payload) != self.length:
            raise FrameError(f"{self.name}: {len(payload)} bytes, expected {self.length}")
        return self._codec.unpack(payload)

    def build(self, values: Mapping[str, int]) -> bytes:
        """Encode through construct (the definition itself); for tests and tools."""
        return self.struct.build(dict(values))

    def parse(self, payload: bytes) -> dict[str, int]:
        """Decode through construct (the definition itself)."""
        container = self.struct.parse(payload)
        return {name: container[name] for name in self.names}

    def unknown_values(self, values: Mapping[str, float]) -> tuple[str, ...]:
        """The enumerated fields of decoded ``values`` whose value is no member of its
        enumeration (a newer or a faulty sender): to count and show, never to fail on."""
        return tuple(f.name for f in self.fields
                     if f.values is not None and not is_member(f.values, values[f.name]))

    def physical(self, payload: bytes) -> dict[str, float]:
        """Decoded values in physical units (raw · scale)."""
        return {f.name: v * f.scale for f, v in zip(self.fields, self.decode(payload),
                                                    strict=True)}


def is_member(kind: type[enum.IntEnum], value: float) -> bool:
    """Whether ``value`` (as decoded: an int, or a float of an integer) is a member of
    ``kind``."""
    return value == int(value) and int(value) in kind._value2member_map_


def member_name(kind: type[enum.IntEnum], value: float) -> str:
    """The member's name, or ``unknown N`` for a value ``kind`` does not have: what a
    display shows of a value from the bus."""
    return kind(int(value)).name if is_member(kind, value) else f"unknown {int(value)}"


class FrameError(ValueError):
    """A cyclic frame has the wrong length or contents."""


SPEED_LSB_RAD_S = 1e-8
"""Speed fields: 1e-8 rad/s per LSB (int32: ±21.47 rad/s)."""
TORQUE_LSB_NM = 1e-6
"""Actuator torque: 1 µN·m per LSB (int32)."""
TERM_LSB_NM = 1e-4
"""Telemetry torque terms: 0.1 mN·m per LSB (int16: ±3.27 N·m)."""
ANGLE_LSB_RAD = 1e-8
"""Position setpoints: 1e-8 rad per LSB (int32: ±21.47 rad)."""


class StatusBit(enum.IntFlag):
    """Sensor frame ``status`` bits."""

    GYRO_VALID = 0x01
    ENCODER_VALID = 0x02


class TelemetryFlag(enum.IntFlag):
    """Telemetry D ``flags`` bits (low nibble; the high nibble carries the control mode)."""

    STATIC_ZONE = 0x01
    SATURATED = 0x02
    SEQUENCER = 0x04


class DriveState(enum.IntEnum):
    """CiA 402 power drive states (statusword semantics, compact codes)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    FAULT_REACTION_ACTIVE = 5
    FAULT = 6


class FaultCode(enum.IntEnum):
    """Emergency / fault-log codes (CANopen-style ranges)."""

    NONE = 0x0000
    SYNC_TIMEOUT = 0x8130
    SENSOR_TIMEOUT = 0x8131
    SETPOINT_INVALID = 0x8600
    IMAGE_INVALID = 0x6310
    SEQUENCE_ABORTED = 0x8700


class SequencerState(enum.IntEnum):
    IDLE = 0
    RUNNING = 1
    DONE = 2
    ABORTED = 3
    ARMED = 4
    """Uploaded with a start tick (routine SEQUENCER_AT); starts on that SYNC."""


SYNC = FrameSpec("SYNC", None, (
    Field("tick", Int16ul, 1, "", "SYNC counter (wraps at 65536)"),
), "Start of a control period; the platform samples its sensors on it", "platform", "T",
    buses=(HOST_BUS, RIG_BUS))

SENSOR = FrameSpec("SENSOR", Function.SENSOR, (
    Field("gyro_rate", Int32sl, SPEED_LSB_RAD_S, "rad/s", "inertial rate of the payload"),
    Field("encoder", Int16ul, 1, "count", "relative angle, low 16 bits of the encoder count"),
    Field("sync_tick", Int8ul, 1, "", "low byte of the SYNC counter it was sampled on"),
    Field("status", Int8ul, 1, "", "StatusBit flags"),
), "Gyro and encoder sampled at SYNC", "platform", "T", buses=(RIG_BUS,), emulator_only=True)

ACTUATOR = FrameSpec("ACTUATOR", Function.ACTUATOR, (
    Field("torque", Int32sl, TORQUE_LSB_NM, "N*m", "motor torque command"),
    Field("sync_tick", Int8ul, 1, "", "low byte of the SYNC counter it answers"),
    Field("enabled", Int8ul, 1, "", "1 when the drive is in operation enabled"),
), "Torque command computed from the sensor frame of the same period", "drive", "T",
    buses=(RIG_BUS,), emulator_only=True)

SETPOINT = FrameSpec("SETPOINT", Function.SETPOINT, (
    Field("controlword", Int16ul, 1, "", "CiA 402 controlword"),
    Field("mode", Int8ul, 1, "", "ControlMode", ControlMode),
    Field("reserved", Int8ul, 1, "", "0"),
    Field("value", Int32sl, 1, "", "speed 1e-8 rad/s, torque 1e-6 N*m, or position 1e-8 rad "
          "(relative to the angle on entering position mode), by mode"),
), "Host command: state-machine transitions and a manual reference", "host", "event")

TELEMETRY_A = FrameSpec("TELEMETRY_A", Function.TELEMETRY_A, (
    Field("tick", Int16ul, 1, "", "drive tick counter (low 16 bits)"),
    Field("reference", Int32sl, SPEED_LSB_RAD_S, "rad/s", "speed reference r"),
    Field("feedforward", Int16sl, TERM_LSB_NM, "N*m",
          "friction compensation: the look-up feed-forward plus the observer's estimate"),
), "Telemetry 1/4: reference and feed-forward", "drive", "T × divider")

TELEMETRY_B = FrameSpec("TELEMETRY_B", Function.TELEMETRY_B, (
    Field("tick", Int16ul, 1, "", "drive tick counter (low 16 bits)"),
    Field("measured", Int32sl, SPEED_LSB_RAD_S, "rad/s", "measured speed the tick used"),
    Field("command", Int16sl, TERM_LSB_NM, "N*m", "torque command"),
), "Telemetry 2/4: measured speed and command", "drive", "T × divider")

TELEMETRY_C = FrameSpec("TELEMETRY_C", Function.TELEMETRY_C, (
    Field("tick", Int16ul, 1, "", "drive tick counter (low 16 bits)"),
    Field("u_p", Int16sl, TERM_LSB_NM, "N*m", "proportional term"),
    Field("u_i", Int16sl, TERM_LSB_NM, "N*m", "integral term"),
    Field("u_d", Int16sl, TERM_LSB_NM, "N*m", "derivative term"),
), "Telemetry 3/4: PID terms", "drive", "T × divider")

TELEMETRY_D = FrameSpec("TELEMETRY_D", Function.TELEMETRY_D, (
    Field("tick", Int16ul, 1, "", "drive tick counter (low 16 bits)"),
    Field("u_g", Int16sl, TERM_LSB_NM, "N*m", "acceleration feedback (subtracted)"),
    Field("state", Int8ul, 1, "", "CiA 402 state (DriveState)", DriveState),
    Field("flags", Int8ul, 1, "", "TelemetryFlag bits | mode << 4"),
    Field("encoder", Int16ul, 1, "count",
          "relative angle the tick used: low 16 bits of the encoder count"),
), "Telemetry 4/4: acceleration feedback, state, flags, encoder", "drive", "T × divider")

HEARTBEAT = FrameSpec("HEARTBEAT", Function.HEARTBEAT, (
    Field("state", Int8ul, 1, "", "CiA 402 state (DriveState)", DriveState),
    Field("mode", Int8ul, 1, "", "ControlMode", ControlMode),
    Field("sequencer", Int8ul, 1, "", "SequencerState", SequencerState),
    Field("error_register", Int8ul, 1, "", "CANopen error register (bit 0: generic)"),
    Field("telemetry_divider", Int16ul, 1, "",
          "telemetry every this many SYNCs (0: off, or held back by the programming session)"),
    Field("telemetry_frames", Int8ul, 1, "", "telemetry frames sent: bit 0 = A ... bit 3 = D"),
), "Liveness, state and the telemetry schedule (sent at once when any of them changes, so a "
   "listener knows the telemetry stride before the first frame at the new rate)", "drive",
   "100 ms")

EMERGENCY = FrameSpec("EMERGENCY", Function.EMERGENCY, (
    Field("error_code", Int16ul, 1, "", "FaultCode", FaultCode),
    Field("error_register", Int8ul, 1, "", "CANopen error register"),
    Field("tick", Int32ul, 1, "", "drive tick of the fault"),
    Field("reserved", Int8ul, 1, "", "0"),
), "Fault entered (CANopen EMCY layout: code, register, manufacturer data)", "drive", "event")

class RigFlag(enum.IntFlag):
    """RIG_CONTROL ``flags`` bits."""

    RESTART = 0x01
    """Restart the axis at the SYNC instant ``at_tick``: at rest, aligned with the base, bristles
    relaxed, base time zero, noise reseeded with ``seed``, friction scaled by
    ``friction_scale``."""
    BASE_MOTION = 0x02
    """After the restart the base runs the platform's configured motion (else it is still)."""
    TRUTH = 0x04
    """Send RIG_TRUTH every period (applies at once)."""
    ORACLE = 0x08
    """After the restart the axis adds its own friction torque of the previous control period
    to every torque command: the oracle compensation, a diagnostic bound for any friction
    compensator that only an emulator can give (never a controller)."""


ANGLE_TRUTH_LSB_RAD = 1e-8
"""RIG_TRUTH inertial angle: 1e-8 rad per LSB (int32: ±21.47 rad)."""
BASE_ANGLE_LSB_RAD = 1e-5
"""RIG_TRUTH base angle: 1e-5 rad per LSB (int16: ±0.33 rad, ±18.8°)."""
FRICTION_SCALE_LSB = 1e-4
"""RIG_CONTROL friction scale: 1e-4 per LSB (10000 = the configured friction)."""

RIG_CONTROL = FrameSpec("RIG_CONTROL", Function.RIG_CONTROL, (
    Field("at_tick", Int16ul, 1, "", "SYNC counter whose instant a RESTART takes effect at"),
    Field("seed", Int16ul, 1, "", "noise seed of the restarted axis"),
    Field("friction_scale", Int16ul, FRICTION_SCALE_LSB, "",
          "friction drift factor of the restarted axis (1 = as configured)"),
    Field("flags", Int8ul, 1, "", "RigFlag bits"),
    Field("reserved", Int8ul, 1, "", "0"),
), "Emulator test rig only (no drive uses it): restart an axis in a defined state at a "
   "given SYNC, so that an experiment armed for the same tick is reproducible", "host",
   "event", emulator_only=True)

RIG_TRUTH = FrameSpec("RIG_TRUTH", Function.RIG_TRUTH, (
    Field("tick", Int16ul, 1, "", "SYNC counter of the sampling instant"),
    Field("inertial_angle", Int32sl, ANGLE_TRUTH_LSB_RAD, "rad",
          "true inertial angle of the payload (0 at the restart)"),
    Field("base_angle", Int16sl, BASE_ANGLE_LSB_RAD, "rad", "base angle"),
), "Emulator test rig only: ground truth sampled at SYNC (the reference sensor of a real "
   "rig), sent after the period's actuator frame so it never delays the control loop",
   "platform", "T (RigFlag.TRUTH)", emulator_only=True)

CYCLIC_FRAMES: tuple[FrameSpec, ...] = (SYNC, SENSOR, ACTUATOR, SETPOINT, TELEMETRY_A,
                                        TELEMETRY_B, TELEMETRY_C, TELEMETRY_D, HEARTBEAT,
                                        EMERGENCY, RIG_CONTROL, RIG_TRUTH)
TELEMETRY_FRAMES = (TELEMETRY_A, TELEMETRY_B, TELEMETRY_C, TELEMETRY_D)

# -- the telemetry schedule -------------------------------------------------------------------
TELEMETRY_ALL = 0x0F
"""Telemetry frame mask with every frame (bit 0 = A ... bit 3 = D)."""
TELEMETRY_TRACKING = 0x03
"""A and B: reference, feed-forward, measured speed and command; what the experiments and
identification read, and the default stream."""
TELEMETRY_DIVIDER_DEFAULT = 4
"""Telemetry every 4th SYNC by default: reference, measured speed and command at 250 Hz per
axis, so three axes and their services fit on one 1 Mbit/s bus (SPEC.md, "Worst-case bus
load"). One axis under investigation runs divider 1: every tick."""
TELEMETRY_MASK_DEFAULT = TELEMETRY_TRACKING


def telemetry_phase(node_id: int, divider: int) -> int:
    """The SYNC counter phase (0..divider-1) of node ``node_id``'s telemetry: axes take turns,
    so at divider 4 nodes 1, 2 and 3 never send in the same period."""
    return (node_id - 1) % divider if divider else 0


def telemetry_due(sync_counter: int, node_id: int, divider: int) -> bool:
    """Whether node ``node_id`` sends telemetry in the period of SYNC ``sync_counter`` (16-bit).
    A divider that does not divide 65536 has one shorter interval where the counter wraps."""
    return divider > 0 and (sync_counter - telemetry_phase(node_id, divider)) % divider == 0


def heartbeat_phase(node_id: int, heartbeat_ticks: int) -> int:
    """The period (0..heartbeat_ticks-1) of each heartbeat interval in which node ``node_id``
    sends its periodic heartbeat: one the default telemetry schedule leaves free (the last of
    every :data:`TELEMETRY_DIVIDER_DEFAULT` periods), a different one per node, so no period
    carries two heartbeats or a heartbeat and telemetry."""
    d = TELEMETRY_DIVIDER_DEFAULT
    return (d * (node_id - 1) + d - 1) % heartbeat_ticks


def buses_of(arbitration_id: int) -> tuple[str, ...]:
    """The buses a frame with this identifier travels on (services: the host bus)."""
    known = frame_for_id(arbitration_id)
    return known[0].buses if known is not None else (HOST_BUS,)


class Controlword(enum.IntEnum):
    """CiA 402 controlword commands (the bit patterns that select a transition)."""

    DISABLE_VOLTAGE = 0x0000
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


ENABLE_SEQUENCE: tuple[tuple[Controlword, DriveState], ...] = (
    (Controlword.SHUTDOWN, DriveState.READY_TO_SWITCH_ON),
    (Controlword.SWITCH_ON, DriveState.SWITCHED_ON),
    (Controlword.ENABLE_OPERATION, DriveState.OPERATION_ENABLED),
)
"""CiA 402 from switch-on disabled to operation enabled: each controlword and the state it
leads to."""


def frame_for_id(arbitration_id: int) -> tuple[FrameSpec, int] | None:
    """(frame, node id) for a cyclic identifier; None for others (services, unknown)."""
    if arbitration_id == SYNC_ID:
        return SYNC, 0
    function, node = arbitration_id & ~0x7F, arbitration_id & 0x7F
    if node == 0:
        return None
    for spec in CYCLIC_FRAMES:
        if spec.function is not None and int(spec.function) == function:
            return spec, node
    return None
