"""The embedded emulator: platform and drive(s) on a private python-can virtual channel, run
in virtual time in a background thread, so host code talks to it exactly as to a real bus."""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass

import can

from firmware_sim.flash import Flash
from firmware_sim.netsim import Network
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.runner import SimRunner
from firmware_sim.transport import PythonCanPort
from protocol.image import ControllerImage

_channels = itertools.count()


@dataclass
class EmbeddedEmulator:
    """Start with :meth:`start`; ``bus`` is the host's end. Use as a context manager."""

    platform: PlatformConfig
    images: dict[int, ControllerImage]
    flashes: dict[int, Flash] | None = None
    """With flash the drives boot from it (``images`` are then the factory images)."""

    def start(self) -> EmbeddedEmulator:
        channel = self.channel = f"fcpid-embedded-{next(_channels)}"
        self.network = Network(self.platform, self.images, flashes=self.flashes)
        self._sim_bus = can.Bus(interface="virtual", channel=channel)
        self.runner = SimRunner(self.network, [PythonCanPort(self._sim_bus)])
        self._thread = threading.Thread(target=self.runner.run, daemon=True,
                                        name="fcpid-embedded")
        self._thread.start()
        self.bus = can.Bus(interface="virtual", channel=channel)
        return self

    def stop(self) -> None:
        self.runner.stop_requested = True
        self._thread.join(10)
        self.bus.shutdown()
        self._sim_bus.shutdown()

    def __enter__(self) -> EmbeddedEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
