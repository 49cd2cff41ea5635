"""SPEC.md lists every field of the image definitions (so the document cannot drift)."""

from __future__ import annotations

from pathlib import Path

from protocol.image import DirectionStruct, HeaderStruct, ParamsStruct, SectionKind

SPEC = (Path(__file__).resolve().parents[2] / "protocol" / "SPEC.md").read_text()


def _names(struct) -> list[str]:
    return [sc.name for sc in struct.subcons if sc.name]


def test_every_image_field_is_documented() -> None:
    for name in _names(HeaderStruct) + _names(ParamsStruct):
        assert f"`{name}`" in SPEC, name
    for name in _names(DirectionStruct):
        assert f"`.{name}`" in SPEC, name
    for kind in SectionKind:
        assert f"`{kind.name}`" in SPEC, kind.name


def test_documented_sizes_match() -> None:
    assert HeaderStruct.sizeof() == 36 and "36 bytes" in SPEC
    assert f"{ParamsStruct.sizeof()} bytes" in SPEC
