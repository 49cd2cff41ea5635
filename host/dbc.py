"""DBC export of the cyclic frames, generated from ``protocol.frames`` (one definition).

Messages are emitted per node id (the identifier carries the node), named ``NAME_N``; SYNC once.
cantools writes the file, so any standard tool (cantools, SavvyCAN, Vector) decodes traffic.
"""

from __future__ import annotations

from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import LinearConversion

from protocol.frames import CYCLIC_FRAMES, SYNC, SYNC_ID, FrameSpec, can_id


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


def build_database(node_ids: list[int]) -> Database:
    """A cantools database of every cyclic frame for ``node_ids``."""
    messages = [Message(frame_id=SYNC_ID, name=SYNC.name, length=SYNC.length,
                        signals=_signals(SYNC), comment=SYNC.doc, senders=["platform"])]
    for n in node_ids:
        for spec in CYCLIC_FRAMES:
            if spec.function is None:
                continue
            messages.append(Message(frame_id=can_id(spec.function, n), name=f"{spec.name}_{n}",
                                    length=spec.length, signals=_signals(spec),
                                    comment=spec.doc, senders=[spec.sender]))
    return Database(messages=messages)


def dbc_text(node_ids: list[int]) -> str:
    """The DBC file for ``node_ids``."""
    return build_database(node_ids).as_dbc_string()
