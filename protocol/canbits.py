"""Exact on-the-wire length of classical CAN frames (bit stuffing included), for bus timing.

A data frame with an 11-bit identifier is SOF, identifier, RTR, IDE, r0, DLC, data, CRC-15
(the stuffed part), then CRC delimiter, ACK slot, ACK delimiter and 7 bits of EOF, followed by
3 bits of intermission before the next frame may start. After five equal bits in the stuffed
part the transmitter inserts one complementary bit (ISO 11898-1).
"""

from __future__ import annotations

UNSTUFFED_TRAILER_BITS = 1 + 1 + 1 + 7  # CRC delimiter, ACK slot, ACK delimiter, EOF
INTERMISSION_BITS = 3


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def stuffed_bits(arbitration_id: int, data: bytes) -> int:
    """Bits from SOF to the end of the CRC after stuffing, for a standard data frame."""
    if not 0 <= arbitration_id < 1 << 11:
        raise ValueError(f"standard identifier 0x{arbitration_id:x} out of range")
    if len(data) > 8:
        raise ValueError(f"classical CAN carries at most 8 data bytes, got {len(data)}")
    bits = [0, *_bits(arbitration_id, 11), 0, 0, 0, *_bits(len(data), 4)]
    for byte in data:
        bits += _bits(byte, 8)
    bits += _bits(_crc15(bits), 15)
    count, run, last = 0, 0, None
    for bit in bits:
        count += 1
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            count += 1  # the stuff bit, itself the start of a new run
            last, run = 1 - bit, 1
    return count


def frame_bits(arbitration_id: int, data: bytes) -> int:
    """Bus time of one frame in bit times, including intermission."""
    return stuffed_bits(arbitration_id, data) + UNSTUFFED_TRAILER_BITS + INTERMISSION_BITS


def worst_case_frame_bits(data_length: int) -> int:
    """Upper bound for any standard frame of ``data_length`` bytes, intermission included
    (Davis et al. 2007: g + 8s + 13 + floor((g + 8s - 1)/4), g = 34): 135 bits for 8 bytes."""
    stuffable = 34 + 8 * data_length  # SOF..CRC, the part that is stuffed
    return stuffable + UNSTUFFED_TRAILER_BITS + INTERMISSION_BITS + (stuffable - 1) // 4


def frame_time_s(bits: int, bitrate: int) -> float:
    """Seconds for ``bits`` bit times at ``bitrate`` bit/s."""
    return bits / bitrate
