"""Generate firmware/include/fcpid_format.h from the one definition of the image format, and
firmware/include/fcpid_flash_layout.h from the drive's flash layout.

    python tools/gen_firmware_header.py          # rewrite the headers
    python tools/gen_firmware_header.py --check  # exit 1 if a header is out of date

Everything the C port knows about the image layout comes from here: the construct structs of
``protocol/image/`` (field offsets, wire types, decoders into C structs), its constants,
section kinds, feature flags, signature-trailer entries and refusal classes, the Q formats
of ``protocol/scaling.py`` and the control modes of ``protocol/modes.py``. A format change
(a new field, a new section, a new flag, a version bump) is a change to ``protocol/image/``
and a regeneration; only the code that *uses* a new field is written by hand.
The flash layout (sectors, slots, the boot record and provisioning records, their magics and
field offsets) comes from ``firmware_sim/flash.py``, the Python drive's, so both drives read
and write the same flash file. ``tests/firmware/test_format_header.py`` fails when a
committed header differs from what this script writes.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import struct as pystruct  # noqa: E402

from construct import Array, Bytes, FormatField, Padded, Renamed, Struct  # noqa: E402

from firmware import IMAGE_STATUS  # noqa: E402
from firmware_sim import flash  # noqa: E402
from protocol import image as fmt  # noqa: E402
from protocol import scaling  # noqa: E402
from protocol.modes import ControlMode  # noqa: E402

HEADER_PATH = ROOT / "firmware" / "include" / "fcpid_format.h"
LAYOUT_PATH = ROOT / "firmware" / "include" / "fcpid_flash_layout.h"
UDS_PATH = ROOT / "firmware" / "include" / "fcpid_uds_protocol.h"

STRUCTS = (
    ("header", fmt.HeaderStruct, "image header (HEADER_SIZE bytes, ends with its CRC-32)"),
    ("section_header", fmt.SectionHeaderStruct, "section table entry before each payload"),
    ("direction", fmt.DirectionStruct, "per-direction friction coefficients"),
    ("params", fmt.ParamsStruct, "the PARAMS section: every number the tick uses but the LUTs"),
    ("observer", fmt.ObserverStruct, "the OBSERVER section: the observer's model and gain "
     "(phi_q23 row-major)"),
)
"""(C name, construct struct, what it is): each becomes ``fcpid_NAME_t``, offset macros and a
decoder ``fcpid_decode_NAME``. Nested structs must come after the structs they contain."""

_C_TYPES = {"<B": "uint8_t", "<H": "uint16_t", "<L": "uint32_t", "<b": "int8_t",
            "<h": "int16_t", "<l": "int32_t", "<Q": "uint64_t", "<q": "int64_t"}
_READERS = {"uint8_t": "fcpid_rd_u8", "uint16_t": "fcpid_rd_u16", "uint32_t": "fcpid_rd_u32",
            "int8_t": "fcpid_rd_i8", "int16_t": "fcpid_rd_i16", "int32_t": "fcpid_rd_i32"}

SCALING_CONSTANTS = ("Q15_FRAC_BITS", "Q31_FRAC_BITS", "GAIN_FRAC_BITS", "TICK_FRAC_BITS",
                     "INTEGRATOR_FRAC_BITS", "ALPHA_ONE", "POSITION_ERROR_SHIFT")

PRELUDE = """\
/* Little-endian field readers: byte loads, so the image may sit at any address of any
   target (a compiler for a little-endian core that allows unaligned access fuses them). */
static inline uint8_t fcpid_rd_u8(const uint8_t *p) { return p[0]; }
static inline uint16_t fcpid_rd_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}
static inline uint32_t fcpid_rd_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16)
        | ((uint32_t)p[3] << 24);
}
/* Two's complement reinterpretation through the unsigned value (no implementation-defined
   narrowing conversion). */
static inline int8_t fcpid_rd_i8(const uint8_t *p)
{
    uint8_t u = fcpid_rd_u8(p);
    return u < 0x80u ? (int8_t)u : (int8_t)((int)u - 0x100);
}
static inline int16_t fcpid_rd_i16(const uint8_t *p)
{
    uint16_t u = fcpid_rd_u16(p);
    return u < 0x8000u ? (int16_t)u : (int16_t)((int32_t)u - 0x10000);
}
static inline int32_t fcpid_rd_i32(const uint8_t *p)
{
    uint32_t u = fcpid_rd_u32(p);
    return u < 0x80000000u ? (int32_t)u : (int32_t)(u - 0x80000000u) - INT32_C(0x7FFFFFFF) - 1;
}
/* Little-endian field writers (the drive's records and frames). */
static inline void fcpid_wr_u16(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void fcpid_wr_u32(uint8_t *p, uint32_t v)
{
    fcpid_wr_u16(p, v);
    fcpid_wr_u16(p + 2, v >> 16);
}
"""


def _macro(name: str) -> str:
    return "FCPID_" + name.upper()


def struct_fields(struct: Struct) -> list[tuple[str, int, object]]:
    """(name, offset, construct) of every named field; padding only advances the offset."""
    out, offset = [], 0
    for sc in struct.subcons:
        if isinstance(sc, Renamed) and sc.name:
            out.append((sc.name, offset, sc.subcon))
        elif not isinstance(sc, Padded):
            raise TypeError(f"unnamed field {sc!r} in {struct!r}: not a padding")
        offset += sc.sizeof()
    if offset != struct.sizeof():
        raise AssertionError("field sizes do not add up to the struct size")
    return out


def _c_field(subcon: object, nested: dict[int, str]) -> tuple[str, str, str]:
    """(C type, array suffix, decoder statement template with {dst} and {src})."""
    if isinstance(subcon, FormatField):
        ctype = _C_TYPES[subcon.fmtstr]
        return ctype, "", f"{{dst}} = {_READERS[ctype]}({{src}});"
    if isinstance(subcon, Struct) and id(subcon) in nested:
        name = nested[id(subcon)]
        return f"fcpid_{name}_t", "", f"fcpid_decode_{name}({{src}}, &{{dst}});"
    if isinstance(subcon, Bytes):
        n = subcon.length
        return "uint8_t", f"[{n}]", (f"for (i = 0; i < {n}u; i++) {{{{ {{dst}}[i] = ({{src}})[i]; "
                                     "}}")
    if isinstance(subcon, Array) and isinstance(subcon.subcon, FormatField) \
            and isinstance(subcon.count, int):
        n, ctype = subcon.count, _C_TYPES[subcon.subcon.fmtstr]
        width = subcon.subcon.sizeof()
        return ctype, f"[{n}]", (f"for (i = 0; i < {n}u; i++) {{{{\n        {{dst}}[i] = "
                                 f"{_READERS[ctype]}({{src}} + {width}u * i);\n    }}}}")
    raise TypeError(f"no C mapping for {subcon!r}")


def struct_block(name: str, struct: Struct, doc: str, nested: dict[int, str]) -> str:
    fields = struct_fields(struct)
    lines = [f"/* {doc}: {struct.sizeof()} bytes on the wire. */",
             f"#define {_macro(name)}_SIZE {struct.sizeof()}u"]
    lines += [f"#define {_macro(name)}_OFF_{field.upper()} {offset}u"
              for field, offset, _ in fields]
    lines.append(f"typedef struct fcpid_{name} {{")
    decode = []
    needs_index = False
    for field, _offset, subcon in fields:
        ctype, suffix, stmt = _c_field(subcon, nested)
        lines.append(f"    {ctype} {field}{suffix};")
        needs_index |= "for (i" in stmt
        decode.append("    " + stmt.format(dst=f"out->{field}",
                                           src=f"p + {_macro(name)}_OFF_{field.upper()}"))
    lines.append(f"}} fcpid_{name}_t;")
    lines.append(f"static inline void fcpid_decode_{name}(const uint8_t *p, "
                 f"fcpid_{name}_t *out)")
    lines.append("{")
    if needs_index:
        lines.append("    uint32_t i;")
    lines += decode
    lines.append("}")
    return "\n".join(lines)


def _constants() -> str:
    magic = fmt.IMAGE_MAGIC
    if fmt.HeaderStruct.sizeof() != fmt.HEADER_SIZE:  # FCPID_HEADER_SIZE is the struct's size
        raise ValueError("HEADER_SIZE differs from HeaderStruct's size")
    lines = [
        "/* Image constants (protocol/image/). */",
        f"#define FCPID_FORMAT_VERSION {fmt.FORMAT_VERSION}u",
        f"#define FCPID_MAGIC_0 0x{magic[0]:02X}u /* {magic.decode()!r} */",
        *(f"#define FCPID_MAGIC_{i} 0x{b:02X}u" for i, b in enumerate(magic) if i),
        f"#define FCPID_CRC_SIZE {fmt.CRC_SIZE}u",
        f"#define FCPID_MAX_LUT_POINTS {fmt.MAX_LUT_POINTS}u",
        f"#define FCPID_DESIGN_SIZE {fmt.DesignStruct.sizeof()}u /* informational: length "
        "checked, never read */",
        f"#define FCPID_OBSERVER_MAX_STATES {fmt.OBSERVER_MAX_STATES}u /* the observer's "
        "arrays are this size */",
        "",
        "/* Section kinds: each appears exactly once; kinds are 1..FCPID_SECTION_KIND_LAST. */",
    ]
    kinds = sorted(int(k) for k in fmt.SectionKind)
    if kinds != list(range(1, len(kinds) + 1)):
        raise ValueError("the C parser's section mask needs kinds numbered 1..N")
    lines += [f"#define FCPID_SECTION_{k.name} {int(k)}u" for k in fmt.SectionKind]
    lines.append(f"#define FCPID_SECTION_KIND_LAST {len(kinds)}u")
    lines += ["", "/* Feature flags (the PARAMS flags field). */"]
    lines += [f"#define FCPID_FLAG_{f.name} 0x{int(f):04X}u" for f in fmt.FeatureFlag]
    lines.append(f"#define FCPID_FLAGS_KNOWN 0x{int(fmt.FeatureFlag.every()):04X}u")
    lines += ["", "/* The PARAMS coefficients that must not be negative (their rule in",
              "   protocol/image/): X(field) for each. */"]
    lines.append("#define FCPID_PARAMS_NON_NEGATIVE(X)" + "".join(
        f" \\\n    X({name})" for name in fmt.non_negative_coefficients()))
    lines += [
        "",
        "/* Signature trailer after the image CRC (MCUboot-style TLV area): magic u16, total u16,",
        "   then entries type u16, length u16, value[length], each type at most once. */",
        f"#define FCPID_TRAILER_MAGIC 0x{fmt.TRAILER_MAGIC:04X}u",
        f"#define FCPID_TRAILER_INFO_SIZE {fmt.TRAILER_INFO_SIZE}u",
        f"#define FCPID_TLV_HEADER_SIZE {fmt.TLV_HEADER_SIZE}u",
    ]
    for kind in fmt.TlvType:
        lines.append(f"#define FCPID_TLV_{kind.name} 0x{int(kind):02X}u")
        lines.append(f"#define FCPID_TLV_{kind.name}_SIZE {fmt.TLV_LENGTHS[kind]}u")
    lines.append("/* Every entry type the trailer may hold: X(name, type, value length). */")
    lines.append("#define FCPID_TLV_KINDS(X)" + "".join(
        f" \\\n    X({k.name}, FCPID_TLV_{k.name}, FCPID_TLV_{k.name}_SIZE)"
        for k in fmt.TlvType))
    lines += ["", "/* Image refusal classes and their status numbers (firmware.IMAGE_STATUS; "
              "ImageError.code). */", "#define FCPID_IMAGE_OK 0"]
    names = ['"ok"']
    for n, cls in sorted(IMAGE_STATUS.items()):
        lines.append(f"#define FCPID_IMAGE_{cls.code.upper()} {n}")
        names.append(f'"{cls.code}"')
    lines.append(f"#define FCPID_IMAGE_STATUS_NAMES {{ {', '.join(names)} }}")
    lines += ["", "/* Control modes (protocol/modes.py). */"]
    lines += [f"#define FCPID_MODE_{m.name} {int(m)}" for m in ControlMode]
    lines += ["", "/* Fixed-point formats (protocol/scaling.py). */"]
    lines += [f"#define FCPID_{name} {getattr(scaling, name)}" for name in SCALING_CONSTANTS]
    return "\n".join(lines)


def header_text() -> str:
    """The complete text of fcpid_format.h."""
    nested: dict[int, str] = {}
    blocks = []
    for name, struct, doc in STRUCTS:
        blocks.append(struct_block(name, struct, doc, nested))
        nested[id(struct)] = name
    return "\n".join([
        "/* fcpid_format.h: the controller image format, for the C port.",
        " *",
        " * GENERATED by tools/gen_firmware_header.py from protocol/image/,",
        " * protocol/scaling.py and protocol/modes.py. Do not edit: change the Python",
        " * definition and regenerate (tests/firmware/test_format_header.py checks it).",
        " * All multi-byte fields are little-endian. */",
        "#ifndef FCPID_FORMAT_H",
        "#define FCPID_FORMAT_H",
        "",
        "#include <stdint.h>",
        "",
        _constants(),
        "",
        PRELUDE,
        "\n\n".join(blocks),
        "",
        "#endif /* FCPID_FORMAT_H */",
        "",
    ])


BOOT_RECORD_FIELDS = ("magic", "sequence", "active_slot", "state", "trial_boots",
                      "previous_slot", "security_floor", "digest_a", "digest_b", "crc32")
"""The names of flash.BootRecordStruct's fields, in its order."""
PROVISIONING_FIELDS = ("magic", "version", "flags", "public_key", "access_secret", "crc32")
"""The names of flash.ProvisioningStruct's fields, in its order."""


def record_offsets(layout: pystruct.Struct, names: tuple[str, ...]) -> list[tuple[str, int]]:
    """(name, byte offset) of each field of a little-endian, unpadded struct.Struct."""
    codes = re.findall(r"(\d*)([a-zA-Z])", layout.format.lstrip("<"))
    if len(codes) != len(names):
        raise ValueError(f"{layout.format} has {len(codes)} fields, {len(names)} names given")
    out, at = [], 0
    for (count, code), name in zip(codes, names, strict=True):
        out.append((name, at))
        at += pystruct.calcsize(f"<{count}{code}")
    return out


def _magic_u32(magic: bytes) -> str:
    return f"0x{int.from_bytes(magic, 'little'):08X}u /* {magic.decode()!r} */"


def layout_text() -> str:
    """The complete text of fcpid_flash_layout.h."""
    lines = [
        "/* fcpid_flash_layout.h: the drive's flash region, for the C drive.",
        " *",
        " * GENERATED by tools/gen_firmware_header.py from firmware_sim/flash.py (the Python",
        " * drive's layout, so both drives share a flash file). Do not edit: change the Python",
        " * definition and regenerate. Offsets are from the start of the drive's flash region;",
        " * records are little-endian and end with a CRC-32 of the bytes before it. */",
        "#ifndef FCPID_FLASH_LAYOUT_H",
        "#define FCPID_FLASH_LAYOUT_H",
        "",
        f"#define FCPID_FLASH_SECTOR_SIZE {flash.SECTOR_SIZE}u /* erased to 0xFF at once */",
        f"#define FCPID_FLASH_WRITE_UNIT {flash.WRITE_UNIT}u /* programmed in aligned units */",
        f"#define FCPID_FLASH_SIZE {flash.FLASH_SIZE}u",
        *(f"#define FCPID_BOOT_SECTOR_{i} {sector}u"
          for i, sector in enumerate(flash.BOOT_SECTORS)),
        f"#define FCPID_SLOT_SECTORS {flash.SLOT_SECTORS}u",
        f"#define FCPID_SLOT_SIZE {flash.SLOT_SIZE}u",
        *(f"#define FCPID_SLOT_{flash.SLOT_NAMES[slot]}_BASE {base}u"
          for slot, base in sorted(flash.SLOT_BASE.items())),
        f"#define FCPID_PROVISIONING_SECTOR {flash.PROVISIONING_SECTOR}u",
        "",
        "/* The boot record (ping-pong in the two boot sectors; the higher sequence wins). */",
        f"#define FCPID_BOOT_MAGIC {_magic_u32(flash.BOOT_MAGIC)}",
        f"#define FCPID_LEGACY_BOOT_MAGIC {_magic_u32(flash.LEGACY_BOOT_MAGIC)}",
        f"#define FCPID_BOOT_RECORD_SIZE {flash.BootRecordStruct.size}u",
        *(f"#define FCPID_BOOT_RECORD_OFF_{name.upper()} {at}u"
          for name, at in record_offsets(flash.BootRecordStruct, BOOT_RECORD_FIELDS)),
        f"#define FCPID_BOOT_CONFIRMED {flash.CONFIRMED}u",
        f"#define FCPID_BOOT_TRIAL {flash.TRIAL}u",
        f"#define FCPID_MAX_TRIAL_BOOTS {flash.MAX_TRIAL_BOOTS}u",
        "",
        "/* The provisioning record (the factory's: signing key, access secret, flags). */",
        f"#define FCPID_PROVISIONING_MAGIC {_magic_u32(flash.PROVISIONING_MAGIC)}",
        f"#define FCPID_PROVISIONING_VERSION {flash.PROVISIONING_VERSION}u",
        f"#define FCPID_PROVISIONING_SIZE {flash.ProvisioningStruct.size}u",
        *(f"#define FCPID_PROVISIONING_OFF_{name.upper()} {at}u"
          for name, at in record_offsets(flash.ProvisioningStruct, PROVISIONING_FIELDS)),
        f"#define FCPID_ALLOW_LOWER_SECURITY_COUNTER 0x{flash.ALLOW_LOWER_SECURITY_COUNTER:04X}u",
        "",
        "#endif /* FCPID_FLASH_LAYOUT_H */",
        "",
    ]
    return "\n".join(lines)


def _parameter_wire(name: str) -> str:
    """"offset, bytes, signed" of a parameter (``kp_q23`` or ``cw.f_max_q15``) in PARAMS."""
    fields = {n: (o, sc) for n, o, sc in struct_fields(fmt.ParamsStruct)}
    head, _, tail = name.partition(".")
    offset, subcon = fields[head]
    if tail:
        inner = {n: (o, sc) for n, o, sc in struct_fields(subcon)}
        inner_offset, subcon = inner[tail]
        offset += inner_offset
    code = subcon.fmtstr
    return f"{offset}u, {subcon.sizeof()}u, {int(code[-1].islower())}"


def _frame_lines() -> list[str]:
    """The cyclic frames' identifiers, lengths and field offsets (protocol/frames.py), and the
    node's constants (firmware_sim/drive/node.py, firmware_sim/sensing.py)."""
    from firmware_sim import sensing
    from firmware_sim.drive import node
    from protocol import frames

    lines = ["/* Cyclic frames: function codes (identifier = code + node id), layouts. */",
             f"#define FCPID_SYNC_ID 0x{frames.SYNC_ID:03X}u"]
    lines += [f"#define FCPID_FUNCTION_{f.name} 0x{int(f):03X}u" for f in frames.Function]
    for spec in (frames.SYNC, frames.SENSOR, frames.ACTUATOR, frames.SETPOINT,
                 *frames.TELEMETRY_FRAMES, frames.HEARTBEAT, frames.EMERGENCY):
        lines.append(f"#define FCPID_FRAME_{spec.name}_LENGTH {spec.length}u")
        at = 0
        for field in spec.fields:
            lines.append(f"#define FCPID_FRAME_{spec.name}_OFF_{field.name.upper()} {at}u")
            at += field.kind.sizeof()
    lines += [f"#define FCPID_CONTROLWORD_{c.name} 0x{int(c):04X}u" for c in frames.Controlword]
    lines += [f"#define FCPID_FAULT_{c.name} 0x{int(c):04X}u" for c in frames.FaultCode]
    lines += [f"#define FCPID_STATUS_{b.name} 0x{int(b):02X}u" for b in frames.StatusBit]
    lines += [
        f"#define FCPID_TELEMETRY_DIVIDER_DEFAULT {frames.TELEMETRY_DIVIDER_DEFAULT}u",
        f"#define FCPID_TELEMETRY_MASK_DEFAULT 0x{frames.TELEMETRY_MASK_DEFAULT:02X}u",
        f"#define FCPID_NODE_FAULT_LOG_SIZE {node.FAULT_LOG_SIZE}u",
        f"#define FCPID_DEFAULT_MOTION_THRESHOLD_RAD_S {node.DEFAULT_MOTION_THRESHOLD_RAD_S!r}",
        f"#define FCPID_RATE_SHIFT {sensing.RATE_SHIFT}u",
        f"#define FCPID_DEADBAND_COUNTS_PER_TICK {sensing.DEADBAND_COUNTS_PER_TICK!r}",
    ]
    return lines


def uds_text() -> str:
    """The complete text of fcpid_uds_protocol.h: protocol/uds.py's numbers and the drive's
    service timing (firmware_sim/drive/services.py)."""
    from firmware_sim.drive import services
    from protocol import uds
    from protocol.frames import TELEMETRY_ALL, DriveState, SequencerState

    lines = [
        "/* fcpid_uds_protocol.h: the services' numbers, for the C drive.",
        " *",
        " * GENERATED by tools/gen_firmware_header.py from protocol/uds.py, protocol/frames.py",
        " * and firmware_sim/drive/services.py. Do not edit: change the Python definition and",
        " * regenerate. */",
        "#ifndef FCPID_UDS_PROTOCOL_H",
        "#define FCPID_UDS_PROTOCOL_H",
        "",
        "#include <stdint.h>",
        "",
    ]
    for enum_type, prefix in ((uds.Service, "SID"), (uds.Nrc, "NRC"), (uds.Session, "SESSION"),
                              (uds.ResetType, "RESET"), (uds.RoutineControlType, "ROUTINE"),
                              (uds.Routine, "ROUTINE_ID"), (uds.CheckStatus, "CHECK"),
                              (DriveState, "STATE"), (SequencerState, "SEQUENCER"),
                              (uds.Did, "DID")):
        lines.append(f"/* {enum_type.__name__} */")
        lines += [f"#define FCPID_{prefix}_{m.name} 0x{int(m):02X}u" for m in enum_type]
        lines.append("")
    lines += [
        f"#define FCPID_UDS_NEGATIVE_RESPONSE 0x{uds.NEGATIVE_RESPONSE:02X}u",
        f"#define FCPID_UDS_POSITIVE_OFFSET 0x{uds.POSITIVE_OFFSET:02X}u",
        f"#define FCPID_UDS_SEED_SIZE {uds.SEED_SIZE}u",
        f"#define FCPID_UDS_KEY_SIZE {uds.KEY_SIZE}u",
        f"#define FCPID_UDS_TRANSFER_BLOCK {uds.TRANSFER_BLOCK}u",
        f"#define FCPID_UDS_MAX_SEGMENTS {uds.MAX_SEGMENTS}u",
        f"#define FCPID_UDS_MAX_SEGMENT_TICKS {uds.MAX_SEGMENT_TICKS}u",
        f"#define FCPID_UDS_ARM_HORIZON_TICKS {uds.ARM_HORIZON_TICKS}u",
        f"#define FCPID_UDS_SEGMENT_SIZE {uds.SEGMENT_SIZE}u",
        f"#define FCPID_TELEMETRY_ALL 0x{TELEMETRY_ALL:02X}u",
        "",
        *_frame_lines(),
        "",
        "/* The parameter DIDs: X(DID, field of fcpid_params_t, byte offset in the PARAMS",
        "   section, wire bytes, signed) for each. */",
        "#define FCPID_PARAMETER_DIDS(X)" + "".join(
            f" \\\n    X(0x{did:04X}u, {name}, {_parameter_wire(name)})" for name, did in sorted(
                uds.PARAMETER_DIDS.items(), key=lambda item: item[1])),
        f"#define FCPID_UDS_P2_MS {services.P2_MS}u",
        f"#define FCPID_UDS_P2_STAR_10MS {services.P2_STAR_10MS}u",
        f"#define FCPID_UDS_S3_SERVER_NS INT64_C({services.S3_SERVER_NS})",
        f"#define FCPID_UDS_MAX_KEY_ATTEMPTS {services.MAX_KEY_ATTEMPTS}u",
        f"#define FCPID_UDS_LOCKOUT_NS INT64_C({services.LOCKOUT_NS})",
        "",
        "#endif /* FCPID_UDS_PROTOCOL_H */",
        "",
    ]
    return "\n".join(lines)


GENERATED = ((HEADER_PATH, header_text), (LAYOUT_PATH, layout_text), (UDS_PATH, uds_text))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, exit 1 if stale")
    args = parser.parse_args()
    stale = 0
    for path, text_of in GENERATED:
        text = text_of()
        current = path.read_text(encoding="utf-8") if path.exists() else ""
        if args.check:
            if current != text:
                print(f"{path} is out of date: run python tools/gen_firmware_header.py")
                stale = 1
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
    return stale


if __name__ == "__main__":
    sys.exit(main())
