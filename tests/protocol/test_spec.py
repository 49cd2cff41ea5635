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


def test_every_frame_field_and_service_is_documented() -> None:
    from protocol.frames import CYCLIC_FRAMES
    from protocol.uds import Nrc, Service

    for spec in CYCLIC_FRAMES:
        assert f"**{spec.name}**" in SPEC
        for f in spec.fields:
            assert f"`{f.name}`" in SPEC
    for service in Service:
        assert f"0x{int(service):02X} " in SPEC, service.name
    for nrc in Nrc:
        assert f"0x{int(nrc):02X}" in SPEC, nrc.name


def test_trailer_entries_and_format_version_are_documented() -> None:
    from protocol.image import FORMAT_VERSION, TRAILER_MAGIC, TlvType

    for kind in TlvType:
        assert f"| 0x{int(kind):02X} | `{kind.name}` |" in SPEC, kind.name
    assert f"0x{TRAILER_MAGIC:04X}" in SPEC
    assert f"| 4 | `format_version` | u16 | {FORMAT_VERSION} |" in SPEC
