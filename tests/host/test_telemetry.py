"""``fcpid telemetry record --frames``: letters to the drive's TELEMETRY_FRAMES mask."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from host.telemetry import FRAME_LETTERS, frames_mask
from protocol.frames import TELEMETRY_ALL, TELEMETRY_MASK_DEFAULT, TELEMETRY_TRACKING


def test_the_letters_name_the_frames_in_mask_order() -> None:
    assert FRAME_LETTERS == "ABCD"
    assert frames_mask("ABCD") == TELEMETRY_ALL
    assert frames_mask("AB") == TELEMETRY_TRACKING == TELEMETRY_MASK_DEFAULT
    assert (frames_mask("a"), frames_mask("b"), frames_mask("C"), frames_mask("d")) == (1, 2, 4, 8)


@given(st.text(alphabet="ABCDabcd", min_size=1, max_size=12))
def test_any_subset_in_any_order_and_case_is_its_bits(letters: str) -> None:
    expected = 0
    for letter in set(letters.upper()):
        expected |= 1 << "ABCD".index(letter)
    assert frames_mask(letters) == expected


@pytest.mark.parametrize("letters", ["", "E", "AB1", "A B", "ß"])
def test_other_letters_are_a_usage_error(letters: str) -> None:
    with pytest.raises(ValueError, match="telemetry frames are letters of ABCD"):
        frames_mask(letters)
