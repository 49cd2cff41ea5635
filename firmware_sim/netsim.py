"""The simulated CAN network: platform node, drive nodes and outside listeners on one
virtual-time bus (:class:`firmware_sim.simbus.SimBus`), with a rig link per axis beside it.

:meth:`Network.step` runs one control period: the platform's SYNC at its instant, every frame
the nodes send in answer (with the drives' compute slot), the drives' timers. Frames from
outside (a host over socketcand, a python-can bus, a test) enter with :meth:`Network.inject`
at the current virtual time; every frame on a bus is offered to its registered taps.

With ``rig_links=True`` the emulated plant's own frames (sensor and actuator, see
:data:`protocol.frames.RIG_BUS`) leave the host's bus: each axis gets a link of its own to the
platform (channel ``rig<node>``, its SYNC at the same instant as the host bus's), as a real
drive has its gyro and motor wired to itself. The host's bus then carries what a real
installation's bus carries (SYNC, setpoints, telemetry, heartbeats, services) plus the test
rig's frames, and an axis's control loop runs with the same bus timing however many axes
there are. That is the default for more than one axis: three axes' plant frames and telemetry
would not fit on one 1 Mbit/s bus. All channels share one clock, so a run is as deterministic
as on one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_sim.drive.node import DriveConfig, DriveNode
from firmware_sim.flash import Flash, Provisioning
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.node import PlatformNode
from firmware_sim.simbus import EXTERNAL_SENDER, SimBus, SimChannel, SimFrame
from protocol import frames as fr
from protocol.frames import HOST_BUS, RIG_BUS, Function
from protocol.image import ControllerImage

Tap = Callable[[SimFrame], None]


@dataclass
class _Port:
    """Adapts a node's ``on_frame(id, data, now)`` to the bus's ``on_frame(frame, now)``."""

    name: str
    handler: Callable[[int, bytes, int], None]
    accepts: frozenset[int] | None = None

    def on_frame(self, frame: SimFrame, now_ns: int) -> None:
        self.handler(frame.arbitration_id, frame.data, now_ns)

    @property
    def raw_handler(self) -> Callable[[int, bytes, int], None]:
        """The node's own ``(id, data, now)`` handler, which the bus calls directly."""
        return self.handler


def _ids(functions: tuple[Function, ...], node: int) -> frozenset[int]:
    return frozenset(fr.can_id(f, node) for f in functions)


_DRIVE_HOST_INPUTS = (Function.SETPOINT, Function.SERVICE_REQUEST)
_DRIVE_OUTPUTS = (Function.ACTUATOR, Function.TELEMETRY_A, Function.TELEMETRY_B,
                  Function.TELEMETRY_C, Function.TELEMETRY_D, Function.HEARTBEAT,
                  Function.EMERGENCY, Function.SERVICE_RESPONSE)
"""What a drive sends: it counts frames of others that claim these identifiers."""


DriveFactory = Callable[[ControllerImage, DriveConfig, Callable[[int, bytes, int], None],
                         Flash | None], Any]
"""Makes one drive node: (factory image, config, transmit, flash or None) -> an object with
DriveNode's interface (``on_frame``, ``poll``, ``state``, ``counters``, ``provisioning``).
Default: :class:`DriveNode` itself; ``fcpid sim --drive c`` gives the C drive's."""


def rig_channel(node_id: int) -> str:
    """The network channel name of axis ``node_id``'s rig link (served under that name)."""
    return f"{RIG_BUS}{node_id}"


class Network:
    """One platform and its drives on a simulated bus (and rig links, see the module)."""

    def __init__(self, platform: PlatformConfig, images: dict[int, ControllerImage],
                 configs: dict[int, DriveConfig] | None = None,
                 flashes: dict[int, Flash] | None = None,
                 provisioning: dict[int, Provisioning] | None = None,
                 random_bytes: Callable[[int], bytes] | None = None,
                 engine: str | None = None, rig_links: bool | None = None,
                 drive_factory: DriveFactory | None = None) -> None:
        """``provisioning``, ``random_bytes``: the keys and random source of the drives built
        here (not of those given in ``configs``); see :class:`DriveConfig`. ``engine``: the
        tick implementation of drives without a config of their own
        (:mod:`firmware_sim.engines`; None: the process default). ``rig_links``: each axis's
        plant frames on a link of its own (None: when there is more than one drive)."""
        periods = {img.header.period_ns for img in images.values()}
        if len(periods) != 1:
            raise ValueError("all drives on one bus must share the control period")
        self.period_ns = periods.pop()
        self.bus = SimBus(platform.timing.bitrate)
        """The host's bus (the only one without rig links)."""
        separate = len(images) > 1 if rig_links is None else rig_links
        self.rig_links: dict[int, SimBus] = {
            n: SimChannel(self.bus) if separate else self.bus for n in sorted(images)}
        """Per axis, the channel of its plant frames: :attr:`bus` itself unless separate."""
        self.channels: dict[str, SimBus] = {HOST_BUS: self.bus}
        if separate:
            self.channels.update({rig_channel(n): b for n, b in self.rig_links.items()})
        self._channels = tuple(self.channels.items())
        self._routes: dict[int, tuple[SimBus, ...]] = {}
        self.platform = PlatformNode(platform, self.period_ns, sorted(images),
                                     self._transmitter("platform"), engine)
        self._attach_platform(separate)
        self.drives: dict[int, DriveNode] = {}
        compute_ns = round(platform.timing.compute_slot_s * 1e9)
        for n, image in sorted(images.items()):
            cfg = (configs or {}).get(n) or DriveConfig(
                node_id=n, compute_slot_ns=compute_ns,
                encoder_counts_per_rev=platform.encoder.counts_per_rev,
                provisioning=(provisioning or {}).get(n), engine=engine,
                **({"random_bytes": random_bytes} if random_bytes is not None else {}))
            self.drives[n] = (drive_factory or DriveNode)(
                image, cfg, self._transmitter(f"drive{n}"), (flashes or {}).get(n))
            self._attach_drive(n, separate)
        self.taps: list[Tap] = self.bus.taps
        """Outside listeners of the host bus: see every frame but those injected as
        :data:`EXTERNAL_SENDER` (each rig link has its own ``taps``)."""
        self.ticks = 0
        self.peak_period_busy_ns = dict.fromkeys(self.channels, 0)
        """The busiest control period so far after power-on, per channel: bus time in ns."""

    def _attach_platform(self, separate: bool) -> None:
        """The platform node's ports: its actuator frames on each axis's link and the rig's
        controls on the host bus (separate links), or all of them on the one bus."""
        rig_controls = frozenset(self.platform.rig_ids)
        if separate:
            for n, link in self.rig_links.items():
                link.attach(_Port("platform", self.platform.on_frame,
                                  _ids((Function.ACTUATOR,), n)))
            self.bus.attach(_Port("platform", self.platform.on_frame, rig_controls))
        else:
            self.bus.attach(_Port("platform", self.platform.on_frame,
                                  frozenset(self.platform.actuator_ids) | rig_controls))

    def _attach_drive(self, n: int, separate: bool) -> None:
        """Drive ``n``'s ports: on its rig link (SYNC and its sensor) and the host bus
        (setpoints and services) when separate, else every identifier of the one bus."""
        drive = self.drives[n]
        if separate:
            # the drive's tick follows its link's SYNC (its own sampling, on a real drive); on
            # the host bus it takes setpoints and services
            outputs = _ids(_DRIVE_OUTPUTS, n)
            self.rig_links[n].attach(_Port(f"drive{n}", drive.on_frame, frozenset(
                {fr.SYNC_ID, fr.can_id(Function.SENSOR, n)}) | outputs))
            self.bus.attach(_Port(f"drive{n}", drive.on_frame,
                                  _ids(_DRIVE_HOST_INPUTS, n) | outputs))
        else:
            # every identifier but the drive's own outputs: it counts frames that claim them
            self.bus.attach(_Port(f"drive{n}", drive.on_frame))

    def _route(self, arbitration_id: int) -> tuple[SimBus, ...]:
        """The channels a frame goes out on (a SYNC on all), worked out once per identifier."""
        route = self._routes.get(arbitration_id)
        if route is None:
            known = fr.frame_for_id(arbitration_id)
            node = known[1] if known is not None else 0
            buses: list[SimBus] = []
            for name in fr.buses_of(arbitration_id):
                if name == HOST_BUS:
                    buses.append(self.bus)
                elif node in self.rig_links:  # an axis's plant frame: its own link
                    buses.append(self.rig_links[node])
                elif node == 0:  # SYNC: every link
                    buses.extend(self.rig_links.values())
            route = tuple(dict.fromkeys(buses))
            self._routes[arbitration_id] = route
        return route

    def _transmitter(self, name: str) -> Callable[[int, bytes, int], None]:
        """Sends now, or after ``delay_ns`` (frames due at the same instant on the same channel
        go in one event)."""
        if len(self.channels) == 1:
            return self._single_channel_transmitter(name)
        clock = self.bus
        batches: dict[tuple[int, int], list[tuple[int, bytes]]] = {}
        route = self._route

        def flush(key: tuple[int, int], bus: SimBus) -> None:
            bus.send_encoded(name, batches.pop(key))

        def transmit(arbitration_id: int, data: bytes, delay_ns: int) -> None:
            for bus in route(arbitration_id):
                if not delay_ns:
                    bus.send_encoded(name, ((arbitration_id, data),))
                    continue
                key = (clock.now_ns + delay_ns, id(bus))
                batch = batches.get(key)
                if batch is None:
                    batches[key] = [(arbitration_id, data)]
                    clock.schedule(key[0], lambda k=key, b=bus: flush(k, b))
                else:
                    batch.append((arbitration_id, data))
        return transmit

    def _single_channel_transmitter(self, name: str) -> Callable[[int, bytes, int], None]:
        """:meth:`_transmitter` when every frame goes on :attr:`bus` (the per-frame path of
        the one-axis network, which the benchmarks time)."""
        bus = self.bus
        batches: dict[int, list[tuple[int, bytes]]] = {}

        def flush(due: int) -> None:
            bus.send_encoded(name, batches.pop(due))

        def transmit(arbitration_id: int, data: bytes, delay_ns: int) -> None:
            if not delay_ns:
                bus.send_encoded(name, ((arbitration_id, data),))
                return
            due = bus.now_ns + delay_ns
            batch = batches.get(due)
            if batch is None:
                batches[due] = [(arbitration_id, data)]
                bus.schedule(due, lambda: flush(due))
            else:
                batch.append((arbitration_id, data))
        return transmit

    @property
    def now_ns(self) -> int:
        return self.bus.now_ns

    def inject(self, arbitration_id: int, data: bytes, sender: str = EXTERNAL_SENDER,
               channel: str = HOST_BUS) -> None:
        """A frame from outside the simulation, sent now on ``channel``; invalid frames (and
        an unknown channel) raise ValueError."""
        bus = self.channels.get(channel)
        if bus is None:
            raise ValueError(f"no {channel!r} channel on this network")
        bus.send(sender, arbitration_id, bytes(data))

    def step(self, sync: bool = True) -> None:
        """One control period (``sync=False`` withholds SYNC: a dead bus master)."""
        start = self.ticks * self.period_ns
        busy_before = [(name, bus.stats, bus.stats.busy_ns) for name, bus in self._channels]
        if sync:
            self.bus.schedule(start, lambda: self.platform.sync(start))
        end = start + self.period_ns - 1
        self.bus.run_until(end)
        for drive in self.drives.values():  # the drives' once-per-period timer interrupt
            drive.poll(end)
        self.bus.run_until(end)
        if self.ticks:  # power-on, when every drive announces itself at once, is left out
            peak = self.peak_period_busy_ns
            for name, stats, before in busy_before:
                busy = stats.busy_ns - before
                if busy > peak[name]:
                    peak[name] = busy
        self.ticks += 1

    def run(self, ticks: int, sync: bool = True) -> None:
        for _ in range(ticks):
            self.step(sync)

    def load(self) -> dict[str, dict[str, float]]:
        """Per channel: the mean bus load so far and that of the busiest period, with every
        frame at its worst-case stuffed length (unless the bus counts exact lengths)."""
        return {name: {"mean": bus.load, "peak_period": self.peak_period_busy_ns[name]
                       / self.period_ns} for name, bus in self.channels.items()}
