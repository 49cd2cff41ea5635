"""A CAN bus in virtual time: arbitration by identifier, frame durations, delivery.

Nodes attach and get :meth:`SimNode.on_frame` calls. Frames go in with :meth:`SimBus.send`
(checked) or, a simulated node's own encoded frames, :meth:`SimBus.send_encoded`. When the bus
is idle, the lowest identifier among the pending frames wins arbitration and occupies the bus
for its length at the bitrate. By default that is the worst-case stuffed length for its data
length (:func:`protocol.canbits.worst_case_frame_bits`): bus timing then never depends on frame
contents such as the SYNC counter, so an experiment gives the same result whatever tick it
starts on. ``exact_stuffing=True`` uses each frame's exact stuffed length
(:func:`protocol.canbits.frame_bits`) instead, for bus-load studies; the difference is at most
24 bit times (24 µs at 1 Mbit/s) per 8-byte frame. At the end of transmission every node except
the sender receives it with that timestamp. Timed callbacks (:meth:`SimBus.schedule`)
interleave with the frames in time order, ties broken by insertion order, so a run is
deterministic.
Times are integer nanoseconds.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from protocol.canbits import check_frame, frame_bits, worst_case_frame_bits

NS_PER_S = 1_000_000_000
EXTERNAL_SENDER = "external"
"""Sender name of frames put on the bus from outside by code (tests, benchmarks): the taps
do not see them, as a listener does not hear its own transmissions."""


class SimFrame:
    """A classical CAN data frame delivered by the simulated bus (standard 11-bit id).

    ``timestamp_ns`` is the end of transmission, when receivers see it."""

    __slots__ = ("arbitration_id", "data", "sender", "timestamp_ns")

    def __init__(self, arbitration_id: int, data: bytes = b"", sender: str = "",
                 timestamp_ns: int = 0) -> None:
        self.arbitration_id = arbitration_id
        self.data = data
        self.sender = sender
        self.timestamp_ns = timestamp_ns

    def __repr__(self) -> str:
        return (f"SimFrame(0x{self.arbitration_id:03x}, {self.data.hex()}, {self.sender!r}, "
                f"{self.timestamp_ns})")


class SimNode(Protocol):
    """Anything that receives frames from the bus. ``accepts`` is its acceptance filter: a set
    of identifiers, or None for every frame (as a CAN controller's filter registers)."""

    name: str
    accepts: frozenset[int] | None

    def on_frame(self, frame: SimFrame, now_ns: int) -> None: ...


@dataclass
class BusStatistics:
    frames: int = 0
    busy_ns: int = 0
    max_queue: int = 0


class SimBus:
    """The bus, its virtual clock and its event queue."""

    def __init__(self, bitrate: int = 1_000_000, exact_stuffing: bool = False) -> None:
        if not 10_000 <= bitrate <= 1_000_000:
            raise ValueError(f"bitrate {bitrate} outside 10 kbit/s..1 Mbit/s")
        self.bitrate = bitrate
        self.now_ns = 0
        self.nodes: list[SimNode] = []
        self._receivers: list[tuple] = []  # (name, filter or None, handler, raw)
        self._routes: dict[str, dict[int, tuple[tuple[Callable, bool], ...]]] = {}
        self.taps: list[Callable[[SimFrame], None]] = []
        """Observers of every frame on the bus (after the nodes), except frames from
        :attr:`tap_blind_sender`: checked per frame, so they may come and go at any time."""
        self.tap_blind_sender = EXTERNAL_SENDER
        self.stats = BusStatistics()
        self._pending: list[tuple[int, int, str, bytes]] = []  # (id, seq, sender, data)
        self._events: list[tuple[int, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._busy_until_ns = 0
        self._arbitration_scheduled = False
        self._ns_per_bit = NS_PER_S // bitrate if NS_PER_S % bitrate == 0 else 0
        self.exact_stuffing = exact_stuffing
        self._worst_ns = [self._bits_to_ns(worst_case_frame_bits(n)) for n in range(9)]
        self._limit_ns = 0

    def attach(self, node: SimNode) -> None:
        """Connect ``node``; its acceptance filter is read now, as a controller's filter
        registers are set at initialisation."""
        self.nodes.append(node)
        # A node with ``raw_handler(id, data, now)`` gets that called directly, saving a call
        # and an attribute lookup per frame on the hot path.
        raw = getattr(node, "raw_handler", None)
        self._receivers.append((node.name, getattr(node, "accepts", None),
                                raw if raw is not None else node.on_frame, raw is not None))
        self._routes.clear()

    def _route(self, sender: str, ident: int) -> tuple[tuple[Callable, bool], ...]:
        """(handler, raw) of every node that receives ``ident`` from ``sender``, in attach
        order; worked out once per sender and identifier."""
        route = tuple((handler, raw) for name, accepts, handler, raw in self._receivers
                      if name != sender and (accepts is None or ident in accepts))
        self._routes.setdefault(sender, {})[ident] = route
        return route

    def _bits_to_ns(self, bits: int) -> int:
        if self._ns_per_bit:
            return bits * self._ns_per_bit
        return -(-bits * NS_PER_S // self.bitrate)

    def frame_duration_ns(self, arbitration_id: int, data: bytes) -> int:
        """Bus time of a frame, intermission included, in ns (rounded up): worst-case or
        exact stuffing (see the module docstring)."""
        if self.exact_stuffing:
            return self._bits_to_ns(frame_bits(arbitration_id, data, checked=True))
        return self._worst_ns[len(data)]

    def schedule(self, at_ns: int, callback: Callable[[], None]) -> None:
        """Run ``callback`` at virtual time ``at_ns`` (not before now)."""
        now = self.now_ns
        heapq.heappush(self._events, (at_ns if at_ns > now else now, next(self._seq), callback))

    def send(self, sender: str, arbitration_id: int, data: bytes) -> None:
        """Queue a frame from outside the simulated nodes for transmission now; raises
        ValueError for an invalid frame (the nodes use :meth:`send_encoded`)."""
        check_frame(arbitration_id, data)
        self.send_encoded(sender, ((arbitration_id, bytes(data)),))

    def send_encoded(self, sender: str, frames: Iterable[tuple[int, bytes]]) -> None:
        """Queue frames a simulated node encoded with the protocol's own encoders (valid
        identifiers and lengths, ``bytes`` data) for transmission now, unchecked."""
        pending, seq = self._pending, self._seq
        for arbitration_id, data in frames:
            heapq.heappush(pending, (arbitration_id, next(seq), sender, data))
        stats = self.stats
        if len(pending) > stats.max_queue:
            stats.max_queue = len(pending)
        if not self._arbitration_scheduled:
            self._arbitration_scheduled = True
            now, busy = self.now_ns, self._busy_until_ns
            heapq.heappush(self._events, (busy if busy > now else now, next(seq),
                                          self._arbitrate))

    def _request_arbitration(self, at_ns: int) -> None:
        if not self._arbitration_scheduled:
            self._arbitration_scheduled = True
            self.schedule(at_ns, self._arbitrate)

    def _arbitrate(self) -> None:
        # While this runs it is the pending arbitration: deliveries made here need not ask
        # for another one (that would put an event before the next frame's end and force
        # every frame through the event queue).
        self._arbitration_scheduled = True
        pending, events = self._pending, self._events
        worst = None if self.exact_stuffing else self._worst_ns
        stats = self.stats
        while pending:
            if self.now_ns < self._busy_until_ns:
                self.schedule(self._busy_until_ns, self._arbitrate)
                return
            arbitration_id, _, sender, data = heapq.heappop(pending)
            duration = worst[len(data)] if worst is not None else self.frame_duration_ns(
                arbitration_id, data)
            end = self.now_ns + duration
            self._busy_until_ns = end
            stats.frames += 1
            stats.busy_ns += duration
            if end <= self._limit_ns and (not events or events[0][0] > end):
                # Nothing else happens before this frame ends: deliver it now and arbitrate
                # the next one at once. Same order as going through the event queue.
                self.now_ns = end
                self._deliver(arbitration_id, data, sender)
                continue
            self.schedule(end, lambda i=arbitration_id, d=data, s=sender: self._deliver(i, d, s))
            if pending:
                self.schedule(end, self._arbitrate)
            else:
                self._arbitration_scheduled = False
            return
        self._arbitration_scheduled = False

    def _deliver(self, ident: int, data: bytes, sender: str) -> None:
        """End of a frame's transmission (now): every accepting node but the sender gets it.
        Raw handlers take (id, data, now); a SimFrame is built only for the others."""
        now = self.now_ns
        frame = None
        by_sender = self._routes.get(sender)
        route = by_sender.get(ident) if by_sender is not None else None
        if route is None:
            route = self._route(sender, ident)
        for handler, raw in route:
            if raw:
                handler(ident, data, now)
            else:
                if frame is None:
                    frame = SimFrame(ident, data, sender, now)
                handler(frame, now)
        taps = self.taps
        if taps and sender != self.tap_blind_sender:
            if frame is None:
                frame = SimFrame(ident, data, sender, now)
            for tap in taps:
                tap(frame)
        if self._pending and not self._arbitration_scheduled:
            self._request_arbitration(self.now_ns)

    def run_until(self, t_ns: int) -> None:
        """Process every event up to and including ``t_ns``; the clock ends at ``t_ns``."""
        self._limit_ns = t_ns
        events = self._events
        while events and events[0][0] <= t_ns:
            at, _, callback = heapq.heappop(events)
            self.now_ns = at
            callback()
        self.now_ns = max(self.now_ns, t_ns)

    @property
    def load(self) -> float:
        """Fraction of elapsed virtual time the bus was busy."""
        return self.stats.busy_ns / self.now_ns if self.now_ns else 0.0


class SimChannel(SimBus):
    """A further CAN channel of the same simulation (an emulated axis's rig link): arbitration,
    pending frames, taps and statistics of its own, on the clock and the event queue of
    ``first``. Events of both channels interleave in time order, and ``first.run_until`` runs
    them all, so a frame on one channel that causes one on the other is never out of order.
    ``first`` keeps plain attributes: the single-channel hot path is unchanged."""

    def __init__(self, first: SimBus, bitrate: int | None = None) -> None:
        self._first = first
        now, limit = first.now_ns, first._limit_ns
        super().__init__(bitrate or first.bitrate, first.exact_stuffing)
        first.now_ns, first._limit_ns = now, limit  # SimBus.__init__ zeroed the shared clock
        self._events = first._events
        self._seq = first._seq

    @property  # type: ignore[override]
    def now_ns(self) -> int:
        return self._first.now_ns

    @now_ns.setter
    def now_ns(self, value: int) -> None:
        self._first.now_ns = value

    @property
    def _limit_ns(self) -> int:  # type: ignore[override]
        return self._first._limit_ns

    @_limit_ns.setter
    def _limit_ns(self, value: int) -> None:
        self._first._limit_ns = value
