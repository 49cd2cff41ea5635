"""What the drive node and its services share: the drive's configuration and its counters.

A module of its own so that :mod:`firmware_sim.drive.services` can name them without naming
the node (the node imports the services, never the other way round).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_sim.flash import Provisioning
from protocol import frames as fr


@dataclass
class DriveConfig:
    """Per-drive configuration (what a real drive keeps in its non-volatile settings)."""

    node_id: int = 1
    provisioning: Provisioning | None = None
    """The drive's keys. With flash they are written to its provisioning area (the factory
    step) and read back from there at every boot; without, the drive holds them as given.
    None: an unprovisioned drive, which refuses security access (nothing can unlock it)."""
    random_bytes: Callable[[int], bytes] = os.urandom
    """The drive's random source (security-access seeds): injected so tests are repeatable."""
    watchdog_ticks: int = 10
    heartbeat_ticks: int = 100
    """Heartbeat period in control periods, at the node's phase (``fr.heartbeat_phase``), and
    at once on every change of state or telemetry schedule."""
    telemetry_divider: int = fr.TELEMETRY_DIVIDER_DEFAULT
    """Telemetry every this many SYNCs, at the node's phase (DID TELEMETRY_DIVIDER)."""
    compute_slot_ns: int = 100_000
    serial_number: str = "SIM-0001"
    firmware_version: str = "fcpid-drive-sim 0.1.0"
    hardware_id: int = 1
    axis_id: int | None = None
    """The drive's own identity; an image must match it to boot (None: the node id)."""
    confirm_ticks: int = 1000
    """A trial image is confirmed after this many healthy control periods."""
    encoder_counts_per_rev: int = 1 << 20
    """Resolution of the axis encoder the drive is wired to (the base-rate estimate needs it)."""
    telemetry_mask: int = fr.TELEMETRY_MASK_DEFAULT
    """Telemetry frames sent (bit 0 = A ... bit 3 = D); DID TELEMETRY_FRAMES."""
    engine: str | None = None
    """Simulation only: which implementation of the tick runs (:mod:`firmware_sim.engines`);
    None: the process default when the node is made."""


@dataclass
class Counters:
    """What the drive has counted since it was made (an ECUReset keeps them): frames and
    rejections, control periods, missed sensor frames and SYNCs, and the fault log as
    (fault code, tick) pairs. DIDs FRAME_COUNTERS, TICK_COUNTERS and FAULT_LOG read them."""

    received: int = 0
    rejected_length: int = 0
    rejected_id: int = 0
    rejected_service: int = 0
    ticks: int = 0
    missed_sensor: int = 0
    missed_sync: int = 0
    faults: list[tuple[int, int]] = field(default_factory=list)
