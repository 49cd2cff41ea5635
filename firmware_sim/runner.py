"""Run a simulated network against outside ports, in virtual time or paced by the wall clock.

Per control period: frames that arrived on the ports enter the bus, the network runs one
period, and the frames of that period go out to every port but the one they came from.
Virtual time (the default) runs as fast as the ports accept frames and pauses while a port has
no client attached; real time sleeps to each period's deadline and counts the missed ones. A port
that cannot hold the simulation back (a socket CAN bus) makes the run real time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from firmware_sim.netsim import Network
from firmware_sim.simbus import SimFrame
from protocol.frames import HOST_BUS


class Port(Protocol):
    name: str
    paces_simulation: bool
    """True when a slow receiver blocks :meth:`deliver` instead of losing frames."""
    network_channel: str
    """The network channel it serves (:data:`protocol.frames.HOST_BUS` if absent)."""

    @property
    def attached(self) -> bool: ...

    def drain(self): ...

    def deliver(self, frames: list[SimFrame]) -> None: ...

    # Optional: ``serve_in_real_time()``, called when the run keeps the wall clock's pace, for
    # a port that would otherwise let a slow receiver hold the simulation back.

    def request_stop(self) -> None:
        """Make a blocked or coming :meth:`deliver` return soon. Called from a signal handler,
        so it only sets flags: a lock the interrupted main thread holds would never be freed."""
        ...

    @property
    def counters(self) -> dict[str, int | str | None]:
        """What went wrong on the port so far: refused input, failed sends."""
        ...


@dataclass
class RunnerStats:
    ticks: int = 0
    missed_deadlines: int = 0
    inbound_frames: int = 0
    inbound_rejected: int = 0
    wall_s: float = 0.0
    paused_s: float = 0.0


@dataclass
class SimRunner:
    network: Network
    ports: list = field(default_factory=list)
    realtime: bool = False
    stats: RunnerStats = field(default_factory=RunnerStats)
    stop_requested: bool = False

    def __post_init__(self) -> None:
        self._period_frames: dict[str, list[SimFrame]] = {}
        for name, bus in self.network.channels.items():
            collected: list[SimFrame] = []
            self._period_frames[name] = collected
            bus.taps.append(collected.append)
        self._served: list[tuple[Port, str]] = []
        """Each port with the network channel it serves."""
        for port in self.ports:
            channel = getattr(port, "network_channel", HOST_BUS)
            if channel not in self.network.channels:
                raise ValueError(f"{port.name}: this network has no {channel} channel")
            self._served.append((port, channel))
        if self.wall_clock_paced:
            for port in self.ports:
                serve_in_real_time = getattr(port, "serve_in_real_time", None)
                if serve_in_real_time is not None:
                    serve_in_real_time()

    @property
    def wall_clock_paced(self) -> bool:
        """Real time: asked for, or forced by a port that cannot hold the simulation back."""
        return self.realtime or not all(p.paces_simulation for p in self.ports)

    def request_stop(self) -> None:
        """End :meth:`run` after the current period, also when a delivery is blocked on a
        host that stopped reading. Safe in a signal handler and from another thread."""
        self.stop_requested = True
        for port in self.ports:
            port.request_stop()

    def _wait_for_clients(self) -> None:
        if self.wall_clock_paced or all(p.attached for p in self.ports):
            return
        start = time.perf_counter()
        while not self.stop_requested and not all(p.attached for p in self.ports):
            time.sleep(0.01)
        self.stats.paused_s += time.perf_counter() - start

    def run(self, ticks: int | None = None,
            progress: Callable[[RunnerStats], None] | None = None) -> RunnerStats:
        """Run ``ticks`` periods (None: until :attr:`stop_requested`)."""
        period_s = self.network.period_ns * 1e-9
        realtime = self.wall_clock_paced
        start = time.perf_counter()
        n = 0
        while not self.stop_requested and (ticks is None or n < ticks):
            self._wait_for_clients()
            for port, channel in self._served:
                for sender, ident, data in port.drain():
                    self.stats.inbound_frames += 1
                    try:
                        self.network.inject(ident, data, sender, channel)
                    except ValueError:
                        self.stats.inbound_rejected += 1
            self.network.step()
            frames = {}
            for name, collected in self._period_frames.items():
                frames[name], collected[:] = list(collected), []
            for port, channel in self._served:
                port.deliver(frames[channel])
            n += 1
            self.stats.ticks += 1
            if realtime:
                slack = start + n * period_s - time.perf_counter()
                if slack > 0:
                    time.sleep(slack)
                else:
                    self.stats.missed_deadlines += 1
            elif n % 8 == 0:
                time.sleep(0)  # let host threads in this process (an embedded host) run
            if progress is not None and n % 1000 == 0:
                self.stats.wall_s = time.perf_counter() - start
                progress(self.stats)
        self.stats.wall_s = time.perf_counter() - start
        return self.stats
