"""DBC export of the cyclic frames, generated from ``protocol.frames`` (one definition).

Messages are emitted per node id (the identifier carries the node), named ``NAME_N``; SYNC once.
cantools writes the file, so any standard tool (cantools, SavvyCAN, Vector) decodes traffic.
"""

from __future__ import annotations

from collections.abc import Callable

from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import LinearConversion

from protocol.frames import CYCLIC_FRAMES, HOST_BUS, RIG_BUS, SYNC, SYNC_ID, FrameSpec, can_id


def _signals(spec: FrameSpec) -> list[Signal]:
    signals, start = [], 0
    for f in spec.fields:
        lo, hi = f.raw_range
        signals.append(Signal(
            name=f.name, start=start, length=f.bits, byte_order="little_endian",
            is_signed=f.signed,
            conversion=LinearConversion(scale=f.scale, offset=0, is_float=False),
            minimum=lo * f.scale, maximum=hi * f.scale, unit=f.unit or None,
            comment=f.doc or None))
        start += f.bits
    return signals


BUS_SELECTIONS: dict[str, Callable[[FrameSpec], bool]] = {
    "all": lambda spec: True,
    "drive": lambda spec: not spec.emulator_only,
    "host": lambda spec: HOST_BUS in spec.buses,
    "rig": lambda spec: RIG_BUS in spec.buses,
}
"""Which frames a DBC holds: every one; what a real drive's bus carries; the emulator's host
bus (that and the test rig's frames); one of the emulator's rig links (SYNC, sensor,
actuator)."""


def build_database(node_ids: list[int], bus: str = "all") -> Database:
    """A cantools database of the cyclic frames ``bus`` selects (:data:`BUS_SELECTIONS`) for
    ``node_ids``."""
    selected = BUS_SELECTIONS[bus]
    messages = [Message(frame_id=SYNC_ID, name=SYNC.name, length=SYNC.length,
                        signals=_signals(SYNC), comment=SYNC.doc, senders=["platform"])]
    for n in node_ids:
        for spec in CYCLIC_FRAMES:
            if spec.function is None or not selected(spec):
                continue
            messages.append(Message(frame_id=can_id(spec.function, n), name=f"{spec.name}_{n}",
                                    length=spec.length, signals=_signals(spec),
                                    comment=spec.doc, senders=[spec.sender]))
    return Database(messages=messages)


def dbc_text(node_ids: list[int], bus: str = "all") -> str:
    """The DBC file for ``node_ids`` (frames as :func:`build_database` selects them)."""
    return build_database(node_ids, bus).as_dbc_string()
