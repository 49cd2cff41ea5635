"""Exact on-the-wire length of classical CAN frames (bit stuffing included), for bus timing.

A data frame with an 11-bit identifier is SOF, identifier, RTR, IDE, r0, DLC, data, CRC-15
(the stuffed part), then CRC delimiter, ACK slot, ACK delimiter and 7 bits of EOF, followed by
3 bits of intermission before the next frame may start. After five equal bits in the stuffed
part the transmitter inserts one complementary bit (ISO 11898-1).
"""

from __future__ import annotations

UNSTUFFED_TRAILER_BITS = 1 + 1 + 1 + 7  # CRC delimiter, ACK slot, ACK delimiter, EOF
INTERMISSION_BITS = 3


CRC15_POLY = 0x4599


def _crc15_bits(crc: int, value: int, width: int) -> int:
    """Advance CRC-15 over the ``width`` most significant-first bits of ``value``."""
    for i in range(width - 1, -1, -1):
        feedback = ((value >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLY
    return crc


_CRC15_TABLE = tuple(_crc15_bits(top << 7, 0, 8) for top in range(256))
"""CRC-15 byte step: crc' = ((crc << 8) & 0x7FFF) ^ TABLE[(crc >> 7) ^ byte]."""


def _stuff_step(last: int, run: int, value: int, width: int) -> tuple[int, int, int]:
    """Stuff bits inserted while sending ``width`` bits of ``value``: (count, last, run)."""
    count = 0
    for i in range(width - 1, -1, -1):
        bit = (value >> i) & 1
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            count += 1
            last, run = 1 - bit, 1  # the stuff bit starts a new run of the opposite level
    return count, last, run


def _state(last: int, run: int) -> int:
    return last * 5 + run


_STUFF_TABLE = tuple(
    tuple((n, _state(last2, run2)) for n, last2, run2 in
          (_stuff_step(last, run, byte, 8) for byte in range(256)))
    if 1 <= run <= 4 else ()
    for last in (0, 1) for run in range(5)
)
"""Stuffing state s = last_bit·5 + run (run 1..4) -> per byte: (stuff bits, next state)."""
_STUFF_COUNT = tuple(entry[0] for row in _STUFF_TABLE for entry in (row or ((0, 0),) * 256))
_STUFF_NEXT = tuple(entry[1] * 256 for row in _STUFF_TABLE for entry in (row or ((0, 0),) * 256))
"""The same table flattened: index state·256 + byte -> stuff bits, and next state·256."""
_HEAD3 = tuple((n, _state(last, run)) for n, last, run in
               (_stuff_step(2, 0, v, 3) for v in range(8)))
_CRC3 = tuple(_crc15_bits(0, v, 3) for v in range(8))
_TAIL7 = tuple(
    tuple(_stuff_step(last, run, v, 7)[0] for v in range(128)) if 1 <= run <= 4 else ()
    for last in (0, 1) for run in range(5)
)


def stuffed_bits(arbitration_id: int, data: bytes) -> int:
    """Bits from SOF to the end of the CRC after stuffing, for a standard data frame (exact,
    table-driven: byte-wise CRC-15 and a per-byte stuffing transition table)."""
    check_frame(arbitration_id, data)
    return _stuffed_bits(arbitration_id, data)


def _stuffed_bits(arbitration_id: int, data: bytes) -> int:
    # SOF(0), identifier(11), RTR(0), IDE(0), r0(0), DLC(4): 19 bits; 3 bits, then 2 bytes
    header = (arbitration_id << 7) | len(data)
    top = header >> 16
    crc = _CRC3[top]
    count, state = _HEAD3[top]
    state *= 256
    crc_table, counts, nexts = _CRC15_TABLE, _STUFF_COUNT, _STUFF_NEXT
    for byte in ((header >> 8) & 0xFF, header & 0xFF, *data):
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[(crc >> 7) ^ byte]
        index = state + byte
        count += counts[index]
        state = nexts[index]
    index = state + (crc >> 7)
    return (34 + 8 * len(data) + count + counts[index]
            + _TAIL7[nexts[index] >> 8][crc & 0x7F])


def check_frame(arbitration_id: int, data: bytes) -> None:
    """Raise ValueError unless this is a valid classical standard data frame."""
    if not 0 <= arbitration_id < 1 << 11:
        raise ValueError(f"standard identifier 0x{arbitration_id:x} out of range")
    if len(data) > 8:
        raise ValueError(f"classical CAN carries at most 8 data bytes, got {len(data)}")


def frame_bits(arbitration_id: int, data: bytes, checked: bool = False) -> int:
    """Bus time of one frame in bit times, including intermission (``checked``: the caller
    has already validated identifier and length)."""
    bits = _stuffed_bits(arbitration_id, data) if checked else stuffed_bits(arbitration_id, data)
    return bits + UNSTUFFED_TRAILER_BITS + INTERMISSION_BITS


def worst_case_frame_bits(data_length: int) -> int:
    """Upper bound for any standard frame of ``data_length`` bytes, intermission included
    (Davis et al. 2007: g + 8s + 13 + floor((g + 8s - 1)/4), g = 34): 135 bits for 8 bytes."""
    stuffable = 34 + 8 * data_length  # SOF..CRC, the part that is stuffed
    return stuffable + UNSTUFFED_TRAILER_BITS + INTERMISSION_BITS + (stuffable - 1) // 4


def frame_time_s(bits: int, bitrate: int) -> float:
    """Seconds for ``bits`` bit times at ``bitrate`` bit/s."""
    return bits / bitrate
