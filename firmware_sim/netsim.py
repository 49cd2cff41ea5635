"""The simulated CAN network: platform node, drive nodes and outside listeners on one
virtual-time bus (:class:`firmware_sim.simbus.SimBus`).

:meth:`Network.step` runs one control period: the platform's SYNC at its instant, every frame
the nodes send in answer (with the drives' compute slot), the drives' timers. Frames from
outside (a host over socketcand, a python-can bus, a test) enter with :meth:`Network.inject`
at the current virtual time; every frame on the bus is offered to the registered taps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware_sim.drive.node import DriveConfig, DriveNode
from firmware_sim.flash import Flash, Provisioning
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.platform.node import PlatformNode
from firmware_sim.simbus import EXTERNAL_SENDER, SimBus, SimFrame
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


class Network:
    """One platform and its drives on a simulated bus."""

    def __init__(self, platform: PlatformConfig, images: dict[int, ControllerImage],
                 configs: dict[int, DriveConfig] | None = None,
                 flashes: dict[int, Flash] | None = None,
                 provisioning: dict[int, Provisioning] | None = None,
                 random_bytes: Callable[[int], bytes] | None = None,
                 engine: str | None = None) -> None:
        """``provisioning``, ``random_bytes``: the keys and random source of the drives built
        here (not of those given in ``configs``); see :class:`DriveConfig`. ``engine``: the
        tick implementation of drives without a config of their own
        (:mod:`firmware_sim.engines`; None: the process default)."""
        periods = {img.header.period_ns for img in images.values()}
        if len(periods) != 1:
            raise ValueError("all drives on one bus must share the control period")
        self.period_ns = periods.pop()
        self.bus = SimBus(platform.timing.bitrate)
        self.platform = PlatformNode(platform, self.period_ns, sorted(images),
                                     self._transmitter("platform"))
        self.bus.attach(_Port("platform", self.platform.on_frame,
                              frozenset(self.platform.accepted_ids)))
        self.drives: dict[int, DriveNode] = {}
        compute_ns = round(platform.timing.compute_slot_s * 1e9)
        for n, image in sorted(images.items()):
            cfg = (configs or {}).get(n) or DriveConfig(
                node_id=n, compute_slot_ns=compute_ns,
                encoder_counts_per_rev=platform.encoder.counts_per_rev,
                provisioning=(provisioning or {}).get(n), engine=engine,
                **({"random_bytes": random_bytes} if random_bytes is not None else {}))
            drive = DriveNode(image, cfg, self._transmitter(f"drive{n}"),
                              flash=(flashes or {}).get(n))
            self.drives[n] = drive
            # every identifier but the drive's own outputs: it counts frames that claim them
            self.bus.attach(_Port(f"drive{n}", drive.on_frame))
        self.taps: list[Tap] = self.bus.taps
        """Outside listeners: see every frame but those injected as :data:`EXTERNAL_SENDER`."""
        self.ticks = 0

    def _transmitter(self, name: str) -> Callable[[int, bytes, int], None]:
        """Sends now, or after ``delay_ns`` (frames due at the same instant go in one event)."""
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

    def inject(self, arbitration_id: int, data: bytes, sender: str = EXTERNAL_SENDER) -> None:
        """A frame from outside the simulation, sent now; invalid frames raise ValueError."""
        self.bus.send(sender, arbitration_id, bytes(data))

    def step(self, sync: bool = True) -> None:
        """One control period (``sync=False`` withholds SYNC: a dead bus master)."""
        start = self.ticks * self.period_ns
        if sync:
            self.bus.schedule(start, lambda: self.platform.sync(start))
        end = start + self.period_ns - 1
        self.bus.run_until(end)
        for drive in self.drives.values():  # the drives' once-per-period timer interrupt
            drive.poll(end)
        self.bus.run_until(end)
        self.ticks += 1

    def run(self, ticks: int, sync: bool = True) -> None:
        for _ in range(ticks):
            self.step(sync)
