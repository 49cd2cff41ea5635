"""The embedded emulator: platform and drive(s) on a private python-can virtual channel, run
in virtual time in a background thread, so host code talks to it exactly as to a real bus.

It provisions itself with fresh keys at every start (a new signing key, a new access secret
per drive), held in memory only: the one place that needs no key directory, because nothing
outside this process can reach its bus."""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import can
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim.flash import Flash, Provisioning
from firmware_sim.netsim import Network
from firmware_sim.platform.config import PlatformConfig
from firmware_sim.runner import SimRunner
from firmware_sim.transport import PythonCanPort
from host.client import DriveClient
from host.keys import ACCESS_SECRET_BYTES
from protocol.image import ControllerImage
from protocol.signing import raw_public_key, sign_image
from workbench.simulate import drive_factory

_channels = itertools.count()

CLIENT_TIMEOUT_S = 10.0
"""Service timeout of a client of the embedded emulator (s). The drive runs in this process,
so a late answer means the host itself was starved of CPU (a loaded machine), not a dead
drive; the bus default of 2 s would turn that into a failed run."""


@dataclass
class EmbeddedEmulator:
    """Start with :meth:`start`; ``bus`` is the host's end. Use as a context manager."""

    platform: PlatformConfig
    images: dict[int, ControllerImage]
    flashes: dict[int, Flash] | None = None
    """With flash the drives boot from it (``images`` are then the factory images)."""
    random_bytes: Callable[[int], bytes] = field(default=os.urandom, repr=False)
    """Where the fresh keys come from."""

    def start(self) -> EmbeddedEmulator:
        channel = self.channel = f"fcpid-embedded-{next(_channels)}"
        self._signer = Ed25519PrivateKey.from_private_bytes(self.random_bytes(32))
        self._access_secrets = {n: self.random_bytes(ACCESS_SECRET_BYTES) for n in self.images}
        provisioning = {n: Provisioning(raw_public_key(self._signer), secret)
                        for n, secret in self._access_secrets.items()}
        self.network = Network(self.platform, self.images, flashes=self.flashes,
                               provisioning=provisioning, drive_factory=drive_factory())
        self._sim_bus = can.Bus(interface="virtual", channel=channel)
        self.runner = SimRunner(self.network, [PythonCanPort(self._sim_bus)])
        self._thread = threading.Thread(target=self.runner.run, daemon=True,
                                        name="fcpid-embedded")
        self._thread.start()
        self.bus = can.Bus(interface="virtual", channel=channel)
        return self

    def client(self, node_id: int = 1) -> DriveClient:
        """A service client of drive ``node_id`` on this emulator's bus."""
        return DriveClient(self.bus, node_id, access_secret=self._access_secrets[node_id],
                           timeout_s=CLIENT_TIMEOUT_S)

    def sign(self, image_bytes: bytes) -> bytes:
        """``image_bytes`` signed with this emulator's (fresh, in-memory) signing key."""
        return sign_image(image_bytes, self._signer)

    def stop(self) -> None:
        self.runner.request_stop()
        self._thread.join(10)
        self.bus.shutdown()
        self._sim_bus.shutdown()

    def __enter__(self) -> EmbeddedEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
