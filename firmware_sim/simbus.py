"""A CAN bus in virtual time: arbitration by identifier, exact frame durations, delivery.

Nodes attach and get :meth:`SimNode.on_frame` calls. Frames go in with :meth:`SimBus.send`.
When the bus is idle, the lowest identifier among the pending frames wins arbitration and
occupies the bus for its exact stuffed length at the bitrate
(:func:`protocol.canbits.frame_bits`). At the end of transmission every node except the sender
receives it with that timestamp. Timed callbacks (:meth:`SimBus.schedule`) interleave with the
frames in time order, ties broken by insertion order, so a run is deterministic.
Times are integer nanoseconds.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from protocol.canbits import frame_bits

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, order=True)
class SimFrame:
    """A classical CAN data frame on the simulated bus (standard 11-bit identifier)."""

    arbitration_id: int
    data: bytes = b""
    sender: str = field(default="", compare=False)
    timestamp_ns: int = field(default=0, compare=False)
    """End of transmission (when receivers see it)."""


class SimNode(Protocol):
    """Anything that receives frames from the bus."""

    name: str

    def on_frame(self, frame: SimFrame, now_ns: int) -> None: ...


@dataclass
class BusStatistics:
    frames: int = 0
    busy_ns: int = 0
    max_queue: int = 0


class SimBus:
    """The bus, its virtual clock and its event queue."""

    def __init__(self, bitrate: int = 1_000_000) -> None:
        if not 10_000 <= bitrate <= 1_000_000:
            raise ValueError(f"bitrate {bitrate} outside 10 kbit/s..1 Mbit/s")
        self.bitrate = bitrate
        self.now_ns = 0
        self.nodes: list[SimNode] = []
        self.stats = BusStatistics()
        self._pending: list[tuple[int, int, SimFrame]] = []  # (id, seq, frame)
        self._events: list[tuple[int, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._busy_until_ns = 0
        self._arbitration_scheduled = False

    def attach(self, node: SimNode) -> None:
        self.nodes.append(node)

    def frame_duration_ns(self, arbitration_id: int, data: bytes) -> int:
        """Exact bus time of a frame, intermission included, in ns (rounded up)."""
        bits = frame_bits(arbitration_id, data)
        return -(-bits * NS_PER_S // self.bitrate)

    def schedule(self, at_ns: int, callback: Callable[[], None]) -> None:
        """Run ``callback`` at virtual time ``at_ns`` (not before now)."""
        heapq.heappush(self._events, (max(at_ns, self.now_ns), next(self._seq), callback))

    def send(self, sender: str, arbitration_id: int, data: bytes) -> None:
        """Queue a frame for transmission now; raises ValueError for an invalid frame."""
        frame_bits(arbitration_id, bytes(data))  # validates id and length
        frame = SimFrame(arbitration_id, bytes(data), sender)
        heapq.heappush(self._pending, (arbitration_id, next(self._seq), frame))
        self.stats.max_queue = max(self.stats.max_queue, len(self._pending))
        self._request_arbitration(max(self.now_ns, self._busy_until_ns))

    def _request_arbitration(self, at_ns: int) -> None:
        if not self._arbitration_scheduled:
            self._arbitration_scheduled = True
            self.schedule(at_ns, self._arbitrate)

    def _arbitrate(self) -> None:
        self._arbitration_scheduled = False
        if not self._pending:
            return
        if self.now_ns < self._busy_until_ns:
            self._request_arbitration(self._busy_until_ns)
            return
        _, _, frame = heapq.heappop(self._pending)
        duration = self.frame_duration_ns(frame.arbitration_id, frame.data)
        end = self.now_ns + duration
        self._busy_until_ns = end
        self.stats.frames += 1
        self.stats.busy_ns += duration
        delivered = SimFrame(frame.arbitration_id, frame.data, frame.sender, end)
        self.schedule(end, lambda: self._deliver(delivered))
        if self._pending:
            self._request_arbitration(end)

    def _deliver(self, frame: SimFrame) -> None:
        for node in self.nodes:
            if node.name != frame.sender:
                node.on_frame(frame, self.now_ns)
        if self._pending:
            self._request_arbitration(self.now_ns)

    def run_until(self, t_ns: int) -> None:
        """Process every event up to and including ``t_ns``; the clock ends at ``t_ns``."""
        while self._events and self._events[0][0] <= t_ns:
            at, _, callback = heapq.heappop(self._events)
            self.now_ns = at
            callback()
        self.now_ns = max(self.now_ns, t_ns)

    @property
    def load(self) -> float:
        """Fraction of elapsed virtual time the bus was busy."""
        return self.stats.busy_ns / self.now_ns if self.now_ns else 0.0
