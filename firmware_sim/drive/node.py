"""The drive as a CAN node: SYNC-driven tick around the controller image, CiA 402 states,
watchdog, sequencer and services. No threads, no sockets, no wall clock, integers only.

The adapter (simulation or a python-can bus) calls :meth:`DriveNode.on_frame` for every frame
and :meth:`DriveNode.poll` on a timer, both with the current time in ns; the node hands its
frames to ``transmit(arbitration_id, data, delay_ns)``, where ``delay_ns`` is the compute slot
for the frames a tick produces.

Per period: SYNC(n) arrives, the platform answers with the sensor frame sampled at SYNC(n),
and on that sensor frame the drive runs one controller step and sends the actuator frame and
its telemetry. A sensor frame from another period is counted and ignored.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_sim.drive.boot import boot, confirm, install
from firmware_sim.drive.config import Counters, DriveConfig
from firmware_sim.drive.sequencer import Sequencer
from firmware_sim.drive.services import UdsServer
from firmware_sim.engines import default_engine, new_controller
from firmware_sim.flash import (
    Flash,
    read_boot_record,
    read_provisioning,
    write_provisioning,
)
from firmware_sim.sensing import BaseRateEstimator
from protocol import frames as fr
from protocol.frames import (
    Controlword,
    DriveState,
    FaultCode,
    Function,
    SequencerState,
    StatusBit,
)
from protocol.image import ControllerImage
from protocol.isotp import IsoTpEndpoint
from protocol.modes import ControlMode
from protocol.scaling import INT16_MAX, INT16_MIN, INT32_MAX, INT32_MIN
from protocol.uds import Session

Transmit = Callable[[int, bytes, int], None]
_ENCODER_VALID = int(StatusBit.ENCODER_VALID)
# Python 3.11 reads an enum member off its class through a descriptor, ~80 ns a time: the
# once-per-period code reads these module-level names instead.
_OPERATION_ENABLED = DriveState.OPERATION_ENABLED
_FAULT = DriveState.FAULT
_ARMED = SequencerState.ARMED
_PROGRAMMING = Session.PROGRAMMING
_DISABLED = int(ControlMode.DISABLED)
FAULT_LOG_SIZE = 16
DEFAULT_MOTION_THRESHOLD_RAD_S = 5e-4
"""Stop-on-motion threshold: 14 sigma of the reference gyro's noise, far below the sweep."""


class FrameScaling:
    """Integer conversions between the frames' physical units and the image's Q formats,
    derived once from the image header (Q24 multipliers, 64-bit products, round half up)."""

    def __init__(self, image: ControllerImage) -> None:
        h = image.header
        self.speed_fs_1e8 = h.speed_fs_urad_s * 100  # full-scale speed in 1e-8 rad/s
        self.torque_fs_unm = h.torque_fs_unm
        self.k_speed_q24 = (1 << 55) // self.speed_fs_1e8  # Q31 per (1e-8 rad/s), Q24
        self.k_torque_q24 = (1 << 39) // self.torque_fs_unm  # Q15 per µN·m, Q24
        # integrated-angle units per 1e-8 rad, Q24 (computed in two steps to stay in 64 bits)
        self.k_angle_q24 = ((1 << 55) // h.speed_fs_urad_s * 10_000_000) // h.period_ns

    def speed_to_q31(self, value: int) -> int:
        q = (value * self.k_speed_q24 + (1 << 23)) >> 24
        return INT32_MAX if q > INT32_MAX else INT32_MIN if q < INT32_MIN else q

    def torque_to_q15(self, value_unm: int) -> int:
        q = (value_unm * self.k_torque_q24 + (1 << 23)) >> 24
        return INT16_MAX if q > INT16_MAX else INT16_MIN if q < INT16_MIN else q

    def angle_to_units(self, value_1e8: int) -> int:
        return (value_1e8 * self.k_angle_q24 + (1 << 23)) >> 24

    def q31_to_speed(self, q: int) -> int:
        return (q * self.speed_fs_1e8 + (1 << 30)) >> 31

    def q15_to_unm(self, q: int) -> int:
        return (q * self.torque_fs_unm + (1 << 14)) >> 15

    def q31_to_term(self, q: int) -> int:
        """Q31 torque -> telemetry units (1e-4 N·m), saturated to int16."""
        unm = (q * self.torque_fs_unm + (1 << 30)) >> 31
        t = (unm + 50) // 100
        return INT16_MAX if t > INT16_MAX else INT16_MIN if t < INT16_MIN else t

    def q15_to_term(self, q: int) -> int:
        t = (self.q15_to_unm(q) + 50) // 100
        return INT16_MAX if t > INT16_MAX else INT16_MIN if t < INT16_MIN else t


class DriveNode:
    """One axis drive on the bus."""

    def __init__(self, image: ControllerImage | None, config: DriveConfig, transmit: Transmit,
                 flash: Flash | None = None) -> None:
        """With ``flash`` the drive boots from it (``image`` is then only the factory image
        installed into a blank flash); without, it runs ``image``."""
        self.config = config
        self.engine = config.engine or default_engine()
        self.node_id = config.node_id
        self.transmit = transmit
        self.counters = Counters()
        self.ids = {f: fr.can_id(f, config.node_id) for f in Function}
        # the identifiers of the per-tick path as plain ints (no enum hashing per frame)
        ids = self.ids
        self._sensor_id, self._setpoint_id = ids[Function.SENSOR], ids[Function.SETPOINT]
        self._request_id, self._actuator_id = ids[Function.SERVICE_REQUEST], ids[Function.ACTUATOR]
        self._telemetry_ids = tuple(ids[f] for f in (Function.TELEMETRY_A, Function.TELEMETRY_B,
                                                       Function.TELEMETRY_C, Function.TELEMETRY_D))
        self.isotp = IsoTpEndpoint(self._send_isotp)
        self.services = UdsServer(self)
        self.flash = flash
        self.provisioning = config.provisioning
        if flash is not None and config.provisioning is not None \
                and read_provisioning(flash) != config.provisioning:
            write_provisioning(flash, config.provisioning)
        self.trial = False
        self.boot_slot = 0
        self.boot_tick = 0
        if flash is not None:
            if image is not None and read_boot_record(flash)[0] is None:
                install(flash, image.to_bytes())
            self._boot()
        elif image is None:
            raise ValueError("a drive without flash needs an image")
        else:
            self.load_image(image)
        self.now_ns = 0
        self.reset()

    @property
    def identity(self) -> tuple[int, int]:
        """(hardware id, axis id) an image must carry to run on this drive."""
        return self.config.hardware_id, (self.config.axis_id if self.config.axis_id is not None
                                         else self.node_id)

    def _boot(self) -> None:
        self.provisioning = read_provisioning(self.flash)
        result = boot(self.flash, self.identity, self._lower_counters_allowed())
        self.load_image(result.image)
        self.trial, self.boot_slot = result.trial, result.slot
        self.boot_tick = self.counters.ticks

    def _lower_counters_allowed(self) -> bool:
        return self.provisioning is not None and self.provisioning.allow_lower_security_counter

    def reboot(self) -> None:
        """ECUReset: boot again (from flash when there is one) into switch-on disabled."""
        if self.flash is not None:
            self._boot()
        self.reset()

    # -- lifecycle -------------------------------------------------------------------------
    def load_image(self, image: ControllerImage) -> None:
        self.image = image
        self.scaling = FrameScaling(image)
        self.controller = new_controller(image, self.engine)
        self.base_rate = BaseRateEstimator.for_image(self.config.encoder_counts_per_rev, image)
        self.period_ns = image.header.period_ns

    def reset(self) -> None:
        """Power-on state (ECUReset): switch-on disabled, manual reference off, timers clear."""
        self.state = DriveState.SWITCH_ON_DISABLED
        self.controller = new_controller(self.image, self.engine)
        self.base_rate.reset()
        self.sequencer = Sequencer()
        self.manual = (int(ControlMode.DISABLED), 0, 0)
        self.manual_mode = int(ControlMode.DISABLED)
        self.position_origin = 0
        self.last_controlword = 0
        self.sync_seen = False
        self.last_sync_ns = 0
        self.sync_tick = 0
        self.sensor_pending = False
        self.sensor_misses = 0
        self.telemetry_divider = self.config.telemetry_divider
        self.telemetry_mask = self.config.telemetry_mask
        self._telemetry_phase = fr.telemetry_phase(self.node_id, self.telemetry_divider)
        self.watchdog_ticks = self.config.watchdog_ticks
        self.motion_threshold_q31 = self.image.header.scalings.speed_to_q31(
            DEFAULT_MOTION_THRESHOLD_RAD_S)
        self.heartbeat_due = 0
        self.services.reset()

    # -- frames in ------------------------------------------------------------------------
    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int) -> None:
        """Handle one frame from the bus; nothing raised, everything counted."""
        self.now_ns = now_ns
        self.counters.received += 1
        if arbitration_id == fr.SYNC_ID:
            if len(data) != fr.SYNC.length:
                self.counters.rejected_length += 1
                return
            self._on_sync(fr.SYNC.unpack(data)[0], now_ns)
        elif arbitration_id == self._sensor_id:
            if len(data) != fr.SENSOR.length:
                self.counters.rejected_length += 1
                return
            self._on_sensor(data, now_ns)
        elif arbitration_id == self._setpoint_id:
            if len(data) != fr.SETPOINT.length:
                self.counters.rejected_length += 1
                return
            self._on_setpoint(data)
        elif arbitration_id == self._request_id:
            request = self.isotp.on_frame(bytes(data), now_ns)
            if request is not None:
                response = self.services.handle(request, now_ns)
                if response:
                    self.isotp.send(response, now_ns)
                self.services.after_response(now_ns)
        elif arbitration_id in self._own_ids_outbound():
            self.counters.rejected_id += 1  # another node claims our identifiers
        # other identifiers belong to other nodes: not ours to count

    def _own_ids_outbound(self) -> tuple[int, ...]:
        ids = self.ids
        return (ids[Function.ACTUATOR], ids[Function.TELEMETRY_A], ids[Function.TELEMETRY_B],
                ids[Function.TELEMETRY_C], ids[Function.TELEMETRY_D], ids[Function.HEARTBEAT],
                ids[Function.EMERGENCY], ids[Function.SERVICE_RESPONSE])

    def _on_sync(self, tick: int, now_ns: int) -> None:
        if self.sensor_pending:
            self.counters.missed_sensor += 1
            self.sensor_misses += 1
            if self.sensor_misses >= self.watchdog_ticks:
                self.fault(FaultCode.SENSOR_TIMEOUT)
        if self.sync_seen and now_ns - self.last_sync_ns > (3 * self.period_ns) // 2:
            self.counters.missed_sync += (now_ns - self.last_sync_ns) // self.period_ns - 1
        self.sync_seen = True
        self.last_sync_ns = now_ns
        self.sync_tick = tick
        self.sensor_pending = True

    def _on_sensor(self, data: bytes, now_ns: int) -> None:
        gyro, encoder, sync_tick, status = fr.SENSOR.unpack(data)
        if not self.sensor_pending or sync_tick != (self.sync_tick & 0xFF):
            self.counters.rejected_id += 1  # stale or unsolicited sensor frame
            return
        self.sensor_pending = False
        self.sensor_misses = 0
        self._tick(self.scaling.speed_to_q31(gyro), encoder, status, now_ns)

    def _on_setpoint(self, data: bytes) -> None:
        controlword, mode, _, value = fr.SETPOINT.unpack(data)
        self._controlword(controlword)
        if self.sequencer.running:
            return
        s = self.scaling
        if mode == ControlMode.SPEED:
            self.manual = (mode, s.speed_to_q31(value), 0)
        elif mode == ControlMode.TORQUE:
            self.manual = (mode, s.torque_to_q15(value), 0)
        elif mode == ControlMode.POSITION:
            if self.manual_mode != ControlMode.POSITION:
                self.position_origin = self.controller.theta
            self.manual = (mode, 0, self.position_origin + s.angle_to_units(value))
        elif mode == ControlMode.DISABLED:
            self.manual = (int(ControlMode.DISABLED), 0, 0)
        else:
            self.counters.rejected_length += 1  # unknown mode: the frame is malformed
            return
        self.manual_mode = mode

    def _controlword(self, cw: int) -> None:
        previous, self.last_controlword = self.last_controlword, cw
        s = self.state
        if self.services.session == Session.PROGRAMMING and cw & 0x000F in (
                Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION):
            return  # no power stage while the drive is being programmed
        if s == DriveState.FAULT:
            if cw & Controlword.FAULT_RESET and not previous & Controlword.FAULT_RESET:
                self.state = DriveState.SWITCH_ON_DISABLED
            return
        command = cw & 0x000F
        if command & 0x0002 == 0:  # disable voltage
            self._set_state(DriveState.SWITCH_ON_DISABLED)
        elif command == Controlword.SHUTDOWN:
            if s in (DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON,
                     DriveState.OPERATION_ENABLED):
                self._set_state(DriveState.READY_TO_SWITCH_ON)
        elif command == Controlword.SWITCH_ON:
            if s in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self._set_state(DriveState.SWITCHED_ON)
        elif command == Controlword.ENABLE_OPERATION:
            if s == DriveState.SWITCHED_ON:
                self._set_state(DriveState.OPERATION_ENABLED)

    def _set_state(self, state: DriveState) -> None:
        if state != DriveState.OPERATION_ENABLED:
            self.sequencer.abort()
        if state != self.state:
            self.state = state
            # due now: the next tick sends it after its own frames. (Due at 0, the timer sent
            # it at the period's end, where on a shared bus it delayed the next SYNC.)
            self.heartbeat_due = self.now_ns

    def fault(self, code: FaultCode) -> None:
        """Enter FAULT: torque zero, sequence aborted, emergency frame, fault logged."""
        if self.state == DriveState.FAULT:
            return
        self.sequencer.abort()
        self.state = DriveState.FAULT
        self.controller.tick(0, int(ControlMode.DISABLED), 0)
        self.counters.faults.append((int(code), self.counters.ticks))
        del self.counters.faults[:-FAULT_LOG_SIZE]
        self.transmit(self.ids[Function.EMERGENCY],
                      fr.EMERGENCY.encode(int(code), 1, self.counters.ticks & 0xFFFFFFFF, 0), 0)
        self.transmit(self.ids[Function.ACTUATOR],
                      fr.ACTUATOR.encode(0, self.sync_tick & 0xFF, 0), 0)
        self.heartbeat_due = 0

    # -- the control step -----------------------------------------------------------------
    def reference(self, gyro_q31: int = 0) -> tuple[int, int, int]:
        if self.state != _OPERATION_ENABLED:
            return _DISABLED, 0, 0
        if self.sequencer.running:
            return self.sequencer.next_reference(gyro_q31, self.motion_threshold_q31)
        return self.manual

    def _start_armed(self) -> None:
        """The armed sequence starts on this tick from a cleared loop state (the integrated
        angle and tick counter carry on), so its run depends only on what follows."""
        self.controller.reset()
        self.base_rate.reset()
        self.sequencer.start(self.sequencer.steps, self.controller.theta, self.counters.ticks)
        self.heartbeat_due = 0

    def _tick(self, gyro_q31: int, encoder: int, status: int, now_ns: int) -> None:
        seq = self.sequencer
        seq_state = seq.state
        if (seq_state == _ARMED
                and (self.sync_tick & 0xFFFF) == seq.armed_sync_tick):
            self._start_armed()
        if status & _ENCODER_VALID:
            base_rate = self.base_rate.update(gyro_q31, encoder)
        else:
            self.base_rate.reset()
            base_rate = 0
        if self.state == _FAULT:
            mode, ref, pos_ref = _DISABLED, 0, 0
        else:
            mode, ref, pos_ref = self.reference(gyro_q31)
        ctl = self.controller
        cmd = ctl.tick(gyro_q31, mode, ref, pos_ref, base_rate)
        s = self.scaling
        enabled = int(self.state == _OPERATION_ENABLED)
        slot = self.config.compute_slot_ns
        tick = self.counters.ticks
        self.counters.ticks = tick + 1
        self.transmit(self._actuator_id,
                      fr.ACTUATOR.encode(s.q15_to_unm(cmd) if enabled else 0,
                                         self.sync_tick & 0xFF, enabled), slot)
        divider = self.telemetry_divider
        # every divider-th SYNC at this node's phase (axes take turns); in the programming
        # session the axis is disabled: its bus time goes to the download
        if (divider and (self.sync_tick - self._telemetry_phase) % divider == 0
                and self.services.session != _PROGRAMMING):
            t16 = tick & 0xFFFF
            mask = self.telemetry_mask
            tel_ids = self._telemetry_ids
            if mask & 0x01:
                self.transmit(tel_ids[0], fr.TELEMETRY_A.encode(
                    t16, s.q31_to_speed(ctl.r_q31),
                    s.q31_to_term((ctl.ff_q15 << 16) + ctl.obs_q31)), slot)
            if mask & 0x02:
                self.transmit(tel_ids[1], fr.TELEMETRY_B.encode(
                    t16, s.q31_to_speed(gyro_q31), s.q15_to_term(cmd)), slot)
            if mask & 0x04:
                self.transmit(tel_ids[2], fr.TELEMETRY_C.encode(
                    t16, s.q31_to_term(ctl.u_p_q31), s.q31_to_term(ctl.u_i_q31),
                    s.q31_to_term(ctl.u_d_q31)), slot)
            if mask & 0x08:
                flags = (int(ctl.static_active)
                         | (int(abs(ctl.u_pid_q31) >= ctl.image.coefficients.torque_limit_q31)
                            << 1)
                         | (int(self.sequencer.running) << 2) | (mode << 4))
                self.transmit(tel_ids[3], fr.TELEMETRY_D.encode(
                    t16, s.q31_to_term(ctl.u_g_q31), int(self.state), flags, encoder), slot)
        if seq.state != seq_state:
            self.heartbeat_due = 0  # a sequencer state change is reported at once
        if now_ns >= self.heartbeat_due:
            # with SYNC running the heartbeat follows the tick's frames, at a phase fixed by
            # the tick count, so it never delays a SYNC or a sensor frame
            self._heartbeat(slot)

    def _heartbeat(self, delay_ns: int = 0) -> None:
        # the divider in force: 0 while the programming session holds telemetry back
        divider = 0 if self.services.session == _PROGRAMMING else self.telemetry_divider
        self.transmit(self.ids[Function.HEARTBEAT], fr.HEARTBEAT.encode(
            int(self.state), self.reference_mode(), int(self.sequencer.state),
            int(self.state == _FAULT), divider, self.telemetry_mask), delay_ns)
        # The next one is due at the node's phase of the heartbeat interval (a period of its
        # own, free of telemetry: fr.heartbeat_phase). Axes that boot together stay apart;
        # after an event heartbeat the next periodic one comes at that phase.
        ticks = self.config.heartbeat_ticks
        interval = ticks * self.period_ns
        offset = fr.heartbeat_phase(self.node_id, ticks) * self.period_ns
        self.heartbeat_due = self.now_ns - (self.now_ns - offset) % interval + interval

    def set_telemetry(self, divider: int | None = None, mask: int | None = None) -> None:
        """A new telemetry schedule (DIDs TELEMETRY_DIVIDER, TELEMETRY_FRAMES), announced by a
        heartbeat at once: listeners learn the stride before the first frame at it."""
        if divider is not None:
            self.telemetry_divider = divider
            self._telemetry_phase = fr.telemetry_phase(self.node_id, divider)
        if mask is not None:
            self.telemetry_mask = mask
        self.announce()

    def announce(self) -> None:
        """A heartbeat now: the telemetry schedule changed (or telemetry paused/resumed)."""
        self._heartbeat()

    def reference_mode(self) -> int:
        if self.state != _OPERATION_ENABLED:
            return _DISABLED
        if self.sequencer.running:
            return self.sequencer.steps[self.sequencer.index].mode
        return self.manual[0]

    # -- timers ---------------------------------------------------------------------------
    def poll(self, now_ns: int) -> None:
        """Timer interrupt: SYNC watchdog, service timers, paced ISO-TP frames."""
        self.now_ns = now_ns
        if (self.sync_seen and self.state != _FAULT
                and now_ns - self.last_sync_ns > self.watchdog_ticks * self.period_ns):
            self.fault(FaultCode.SYNC_TIMEOUT)
        self.isotp.poll(now_ns)
        self.services.poll(now_ns)
        if (self.trial and self.state != _FAULT
                and self.counters.ticks - self.boot_tick >= self.config.confirm_ticks):
            confirm(self.flash, self.image.header.security_counter,
                    self._lower_counters_allowed())
            self.trial = False
        # without ticks (no SYNC, a fault) the timer keeps the heartbeat alive; while ticks
        # run they send it (one period of grace)
        if now_ns >= self.heartbeat_due + (self.period_ns if self._ticking(now_ns) else 0):
            self._heartbeat()

    def _ticking(self, now_ns: int) -> bool:
        return self.sync_seen and now_ns - self.last_sync_ns <= self.period_ns

    def _send_isotp(self, data: bytes) -> None:
        self.transmit(self.ids[Function.SERVICE_RESPONSE], data, 0)

