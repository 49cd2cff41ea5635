"""The C port's view of the image format is generated from protocol/image/ and in step."""

from __future__ import annotations

import re

from firmware_sim import flash
from protocol import image as fmt
from tools.gen_firmware_header import (
    HEADER_PATH,
    LAYOUT_PATH,
    UDS_PATH,
    header_text,
    layout_text,
    struct_fields,
    uds_text,
)


def test_committed_header_is_what_the_generator_writes() -> None:
    assert HEADER_PATH.read_text(encoding="utf-8") == header_text(), (
        "firmware/include/fcpid_format.h is stale: run python tools/gen_firmware_header.py")


def test_committed_flash_layout_is_what_the_generator_writes() -> None:
    assert LAYOUT_PATH.read_text(encoding="utf-8") == layout_text(), (
        "firmware/include/fcpid_flash_layout.h is stale: run python tools/gen_firmware_header.py")
    m = _macros(layout_text())
    assert m["FCPID_FLASH_SECTOR_SIZE"].startswith(f"{flash.SECTOR_SIZE}u")
    assert m["FCPID_BOOT_RECORD_SIZE"] == f"{flash.BootRecordStruct.size}u"
    assert m["FCPID_BOOT_RECORD_OFF_CRC32"] == f"{flash.BootRecordStruct.size - 4}u"
    assert m["FCPID_PROVISIONING_OFF_CRC32"] == f"{flash.ProvisioningStruct.size - 4}u"
    assert m["FCPID_SLOT_B_BASE"] == f"{flash.SLOT_BASE[1]}u"


def test_committed_uds_numbers_are_what_the_generator_writes() -> None:
    assert UDS_PATH.read_text(encoding="utf-8") == uds_text(), (
        "firmware/include/fcpid_uds_protocol.h is stale: run python tools/gen_firmware_header.py")
    m = _macros(uds_text())
    assert m["FCPID_NRC_INVALID_SIGNATURE"] == "0x51u"
    assert m["FCPID_ROUTINE_ID_CHECK_SLOT"] == "0xFF01u"
    assert m["FCPID_UDS_LOCKOUT_NS"] == "INT64_C(10000000000)"


def _macros(text: str) -> dict[str, str]:
    return dict(re.findall(r"^#define (FCPID_\w+) (.+)$", text, flags=re.MULTILINE))


def test_header_carries_the_python_definitions() -> None:
    m = _macros(header_text())
    assert m["FCPID_FORMAT_VERSION"] == f"{fmt.FORMAT_VERSION}u"
    assert m["FCPID_HEADER_SIZE"] == f"{fmt.HEADER_SIZE}u"
    assert m["FCPID_PARAMS_SIZE"] == f"{fmt.ParamsStruct.sizeof()}u"
    assert m["FCPID_FLAGS_KNOWN"] == f"0x{int(fmt.FeatureFlag.every()):04X}u"
    for flag in fmt.FeatureFlag:
        assert m[f"FCPID_FLAG_{flag.name}"] == f"0x{int(flag):04X}u"
    assert m["FCPID_TRAILER_MAGIC"] == f"0x{fmt.TRAILER_MAGIC:04X}u"
    for kind in fmt.TlvType:
        assert m[f"FCPID_TLV_{kind.name}"] == f"0x{int(kind):02X}u"
        assert m[f"FCPID_TLV_{kind.name}_SIZE"] == f"{fmt.TLV_LENGTHS[kind]}u"
    assert m["FCPID_HEADER_OFF_SECURITY_COUNTER"] == "30u"
    assert m["FCPID_DIRECTION_SIZE"] == f"{fmt.DirectionStruct.sizeof()}u"
    assert m["FCPID_HEADER_OFF_HEADER_CRC32"] == f"{fmt.HEADER_SIZE - fmt.CRC_SIZE}u"
    codes = [cls.code for cls in fmt.ImageError.__subclasses__()]
    assert [m[f"FCPID_IMAGE_{c.upper()}"] for c in codes] == [str(i) for i in
                                                              range(1, len(codes) + 1)]
    for kind in fmt.SectionKind:
        assert m[f"FCPID_SECTION_{kind.name}"] == f"{int(kind)}u"
    assert m["FCPID_SECTION_KIND_LAST"] == f"{len(fmt.SectionKind)}u"
    assert m["FCPID_DESIGN_SIZE"].startswith(f"{fmt.DesignStruct.sizeof()}u ")


def test_header_carries_the_observer_section() -> None:
    """Format 5's OBSERVER section: its flag, kind, size, every field's offset, and arrays of
    the Python's lengths (the tick indexes them up to OBSERVER_MAX_STATES)."""
    text = header_text()
    m = _macros(text)
    n = fmt.OBSERVER_MAX_STATES
    assert m["FCPID_FLAG_OBSERVER"] == "0x0200u"
    assert m["FCPID_SECTION_OBSERVER"] == f"{int(fmt.SectionKind.OBSERVER)}u"
    assert m["FCPID_OBSERVER_MAX_STATES"].startswith(f"{n}u ")
    assert m["FCPID_OBSERVER_SIZE"] == f"{fmt.ObserverStruct.sizeof()}u"
    offsets = {name: offset for name, offset, _ in struct_fields(fmt.ObserverStruct)}
    assert offsets["kd_share_q15"] == 8 and offsets["phi_q23"] == 12
    assert offsets["gain_q23"] == 12 + 4 * (n * n + 2 * n)
    for name, offset in offsets.items():
        assert m[f"FCPID_OBSERVER_OFF_{name.upper()}"] == f"{offset}u"
    for decl in (f"int32_t phi_q23[{n * n}];", f"int32_t gamma_prev_q23[{n}];",
                 f"int32_t gamma_new_q23[{n}];", f"int32_t gain_q23[{n}];",
                 "uint8_t states;", "uint8_t start_mask;", "int32_t bound_q31;"):
        assert f"    {decl}\n" in text, decl
    assert ("out->gain_q23[i] = fcpid_rd_i32(p + FCPID_OBSERVER_OFF_GAIN_Q23 + 4u * i);"
            in text)


def test_a_new_params_field_is_a_regeneration(monkeypatch) -> None:
    """A field appended to the PARAMS struct appears
    in the C struct, its offset macro and its decoder without a hand edit."""
    from construct import Int32sl, Struct

    import tools.gen_firmware_header as gen

    grown = Struct(*fmt.ParamsStruct.subcons, "next_gain_q23" / Int32sl)

    monkeypatch.setattr(gen, "STRUCTS", tuple((n, grown if n == "params" else s, d)
                                              for n, s, d in gen.STRUCTS))
    text = gen.header_text()
    size = fmt.ParamsStruct.sizeof()
    assert f"#define FCPID_PARAMS_OFF_NEXT_GAIN_Q23 {size}u" in text
    assert "    int32_t next_gain_q23;" in text
    assert "out->next_gain_q23 = fcpid_rd_i32(p + FCPID_PARAMS_OFF_NEXT_GAIN_Q23);" in text
    assert f"#define FCPID_PARAMS_SIZE {size + 4}u" in text


def test_the_c_status_numbers_are_written_out_and_cover_every_refusal() -> None:
    """The C parser's status numbers are its interface: pinned here, one per refusal class
    of protocol/image/ (a new class without a number fails), whatever the declaration
    order; the header defines each as the table says."""
    from firmware import IMAGE_STATUS, IMAGE_STATUS_CODES
    from protocol.image import ImageError

    assert {n: cls.code for n, cls in IMAGE_STATUS.items()} == {
        1: "truncated", 2: "crc", 3: "magic", 4: "version", 5: "layout", 6: "value"}
    assert set(IMAGE_STATUS.values()) == set(ImageError.__subclasses__())
    assert IMAGE_STATUS_CODES == ("ok", "truncated", "crc", "magic", "version", "layout",
                                  "value")
    m = _macros(header_text())
    for n, cls in IMAGE_STATUS.items():
        assert m[f"FCPID_IMAGE_{cls.code.upper()}"] == str(n)
