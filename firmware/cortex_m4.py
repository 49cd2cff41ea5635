"""The Cortex-M4 build of the core, executed instruction by instruction under ``unicorn``.

:class:`CortexM4` loads the ELF (``firmware.build``, target ``cortex-m4``) into an emulated
Cortex-M4 with the memory map of its linker script, writes the image bytes into the image
flash sector, and calls the program's functions as an interrupt handler would (arguments in
r0-r3 and on the stack per the AAPCS, return into a halting stub). What it measures:

* instructions per tick: a block hook restricted to the program's code adds up the
  instructions of each executed translation block (disassembled once per block with capstone),
  so the count is exact without a Python call per instruction. It counts what the core issues:
  an instruction inside an IT block whose condition fails is issued as a no-op (and takes its
  cycle), and is counted;
* stack: the stack is painted after boot and the deepest overwritten byte found after the
  ticks (the boot's own stack, parsing the image, is ``boot_stack_bytes``); with ``.data`` and
  ``.bss`` of the ELF that is the RAM the program needs;
* ``.text``: the size of the linked code (core, compiler-rt helpers, start-up).

:class:`CortexM4Controller` wraps it as a drop-in engine for FcpidController (slow: every
tick is an emulator run; use it to check, not to simulate long runs).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capstone import CS_ARCH_ARM, CS_MODE_MCLASS, CS_MODE_THUMB, Cs
from elftools.elf.elffile import ELFFile
from unicorn import UC_ARCH_ARM, UC_HOOK_BLOCK, UC_MODE_MCLASS, UC_MODE_THUMB, Uc, UcError
from unicorn import arm_const as arm

from firmware import observer_state_names, refusal
from firmware.build import artefact
from firmware_sim.controller import FcpidController
from protocol.image import ControllerImage

STACK_PAINT = 0xA5
"""Byte the unused stack is filled with before the first call."""
ARGUMENT_AREA = 16
"""Bytes above the call's stack pointer for stack-passed arguments (int64 pos_ref, int32
base_rate of fcpid_tick): the caller's frame, not counted in the callee's stack use."""
RUN_TIMEOUT_INSTRUCTIONS = 1_000_000
"""A call that runs longer than this is a hang (a tick is a few hundred instructions)."""

_ARG_REGS = (arm.UC_ARM_REG_R0, arm.UC_ARM_REG_R1, arm.UC_ARM_REG_R2, arm.UC_ARM_REG_R3)


def _signed32(r0: int) -> int:
    """r0 as the int32 the AAPCS returns there (narrower types come sign-extended)."""
    return r0 - (1 << 32) if r0 & 0x80000000 else r0


class EmulationError(RuntimeError):
    """The program faulted or did not return under emulation."""


@dataclass
class ElfInfo:
    """What the emulator needs from the ELF: loadable segments, symbols, section sizes."""

    segments: list[tuple[int, bytes]]
    symbols: dict[str, tuple[int, int, bool]]
    """name: (value, size, is a function)"""
    sections: dict[str, tuple[int, int]]
    """name: (address, size)"""

    @classmethod
    def read(cls, path: Path) -> ElfInfo:
        with open(path, "rb") as f:
            elf = ELFFile(f)
            segments = [(seg["p_paddr"], seg.data()) for seg in elf.iter_segments()
                        if seg["p_type"] == "PT_LOAD" and seg["p_filesz"]]
            symbols = {s.name: (s["st_value"], s["st_size"], s["st_info"]["type"] == "STT_FUNC")
                       for s in elf.get_section_by_name(".symtab").iter_symbols() if s.name}
            sections = {s.name: (s["sh_addr"], s["sh_size"]) for s in elf.iter_sections()
                        if s.name}
        return cls(segments, symbols, sections)

    def address(self, name: str) -> int:
        """A symbol's value; a function's address with the Thumb bit cleared."""
        try:
            value, _, is_function = self.symbols[name]
        except KeyError:
            raise EmulationError(f"the Cortex-M4 program has no symbol {name}") from None
        return value & ~1 if is_function else value

    def size(self, section: str) -> int:
        return self.sections.get(section, (0, 0))[1]


@dataclass(frozen=True)
class MemoryFigures:
    """Flash and RAM of the Cortex-M4 program (bytes)."""

    text_bytes: int
    rodata_bytes: int
    data_bytes: int
    bss_bytes: int
    stack_bytes: int

    @property
    def ram_bytes(self) -> int:
        return self.data_bytes + self.bss_bytes + self.stack_bytes


class InstructionCounter:
    """Counts the instructions a program issues in its ``.text``: a block hook adds up the
    instructions of each executed translation block, disassembled once per block."""

    def __init__(self, uc: Uc, info: ElfInfo) -> None:
        self.instructions = 0
        self._block_counts: dict[tuple[int, int], int] = {}
        self._cs = Cs(CS_ARCH_ARM, CS_MODE_THUMB | CS_MODE_MCLASS)
        text_start, text_size = info.sections[".text"]
        uc.hook_add(UC_HOOK_BLOCK, self._on_block, begin=text_start,
                    end=text_start + text_size - 1)

    def _on_block(self, uc: Uc, address: int, size: int, _user: Any) -> None:
        key = (address, size)
        n = self._block_counts.get(key)
        if n is None:
            code = bytes(uc.mem_read(address, size))
            n = self._block_counts[key] = sum(1 for _ in self._cs.disasm_lite(code, address))
        self.instructions += n


def call_function(uc: Uc, info: ElfInfo, halt: int, sp: int, function: str,
                  args: tuple[int, ...], stack: bytes, max_instructions: int) -> int:
    """Run ``function`` of the program as an interrupt handler would call it: up to four
    int32 arguments in r0-r3, ``stack`` at ``sp`` for the rest, returning into ``halt``.
    Returns r0 (unsigned 32-bit); a fault, or no return within ``max_instructions``, raises
    EmulationError. A hook that stops the emulator on purpose (a power cut) leaves the PC
    elsewhere: the caller that asked for the stop checks for it first."""
    if stack:
        uc.mem_write(sp, stack)
    for reg, value in zip(_ARG_REGS, args, strict=False):
        uc.reg_write(reg, value & 0xFFFFFFFF)
    uc.reg_write(arm.UC_ARM_REG_SP, sp)
    uc.reg_write(arm.UC_ARM_REG_LR, halt | 1)
    try:
        uc.emu_start(info.address(function) | 1, halt, count=max_instructions)
    except UcError as exc:
        pc = uc.reg_read(arm.UC_ARM_REG_PC)
        raise EmulationError(f"{function} faulted at 0x{pc:08x}: {exc}") from None
    if uc.reg_read(arm.UC_ARM_REG_PC) != halt:
        raise EmulationError(f"{function} did not return within {max_instructions} "
                             "instructions")
    return uc.reg_read(arm.UC_ARM_REG_R0)


class CortexM4:
    """One emulated Cortex-M4 running the program of ``elf`` (default: the cached build)."""

    def __init__(self, elf: Path | None = None, count_instructions: bool = True) -> None:
        self.info = ElfInfo.read(elf or artefact("cortex-m4"))
        info = self.info
        self.flash_start, self.flash_size = (info.address("__flash_start"),
                                             info.address("__flash_size"))
        self.ram_start, self.ram_size = info.address("__ram_start"), info.address("__ram_size")
        self.stack_top = info.address("__stack_top")
        self.image_slot = info.address("__image_slot")
        self.image_slot_size = info.address("__image_slot_size")
        self.halt = info.address("fcpid_m4_halt")
        uc = self.uc = Uc(UC_ARCH_ARM, UC_MODE_THUMB | UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm.UC_CPU_ARM_CORTEX_M4)
        uc.mem_map(self.flash_start, self.flash_size)
        uc.mem_map(self.ram_start, self.ram_size)
        for address, data in info.segments:
            uc.mem_write(address, data)
        self._counter = InstructionCounter(uc, info) if count_instructions else None
        self.call("fcpid_m4_start")
        self.call_sp = self.stack_top - ARGUMENT_AREA
        self._paint_from = (info.address("__bss_end") + 7) & ~7
        self.boot_stack_bytes = 0
        self.paint_stack()

    def paint_stack(self) -> None:
        """Fill the free stack with the paint byte: :meth:`stack_bytes` measures from here."""
        self.uc.mem_write(self._paint_from,
                          bytes([STACK_PAINT]) * (self.call_sp - self._paint_from))

    @property
    def instructions(self) -> int:
        """Instructions issued in the program's code so far (0 when not counting)."""
        return self._counter.instructions if self._counter else 0

    def call(self, function: str, *args: int, stack: bytes = b"",
             max_instructions: int = RUN_TIMEOUT_INSTRUCTIONS) -> int:
        """Call ``function`` with up to four int32 register arguments and ``stack`` (the
        stack-passed ones); returns r0 (unsigned 32-bit). A call that has not returned after
        ``max_instructions`` raises EmulationError (a hang)."""
        return call_function(self.uc, self.info, self.halt, self.stack_top - ARGUMENT_AREA,
                             function, args, stack, max_instructions)

    def read(self, address: int, size: int) -> bytes:
        return bytes(self.uc.mem_read(address, size))

    def write(self, address: int, data: bytes) -> None:
        self.uc.mem_write(address, data)

    def load_image(self, data: bytes) -> int:
        """Write ``data`` into the image sector and boot it; returns the C refusal status
        (0: FCPID_IMAGE_OK, the axis bound to it)."""
        if len(data) > self.image_slot_size:
            raise ValueError(f"image of {len(data)} bytes exceeds the "
                             f"{self.image_slot_size}-byte image sector")
        self.write(self.image_slot, data)
        status = self.call("fcpid_m4_boot", len(data))
        self.boot_stack_bytes = max(self.boot_stack_bytes, self.stack_bytes())
        self.paint_stack()  # from now on the stack figure is the tick's alone
        return _signed32(status)

    def stack_bytes(self) -> int:
        """Deepest stack use below the call's stack pointer since the last painting (after
        boot: the deepest of the ticks and other calls since)."""
        painted = self.read(self._paint_from, self.call_sp - self._paint_from)
        untouched = len(painted) - len(painted.lstrip(bytes([STACK_PAINT])))
        return self.call_sp - self._paint_from - untouched

    def memory(self) -> MemoryFigures:
        size = self.info.size
        return MemoryFigures(text_bytes=size(".isr_vector") + size(".text"),
                             rodata_bytes=size(".rodata"), data_bytes=size(".data"),
                             bss_bytes=size(".bss"), stack_bytes=self.stack_bytes())

    def field_table(self, struct_name: str) -> dict[str, tuple[int, int, bool]]:
        """{name: (offset, size, signed)} of a C field table, read from target memory."""
        count = struct.unpack("<I", self.read(
            self.info.address(f"fcpid_{struct_name}_field_count"), 4))[0]
        base = self.info.address(f"fcpid_{struct_name}_fields")
        out = {}
        for i in range(count):
            name_ptr, offset, size, signed = struct.unpack("<IHBB", self.read(base + 8 * i, 8))
            raw = self.read(name_ptr, 64)
            out[raw[:raw.index(0)].decode()] = (offset, size, bool(signed))
        return out


_FORMATS = {(1, True): "b", (1, False): "B", (2, True): "h", (2, False): "H", (4, True): "i",
            (4, False): "I", (8, True): "q", (8, False): "Q"}


@dataclass
class TickCosts:
    """Instructions of every tick run, for max and mean."""

    per_tick: list[int] = field(default_factory=list)

    @property
    def max(self) -> int:
        return max(self.per_tick, default=0)

    @property
    def mean(self) -> float:
        return sum(self.per_tick) / len(self.per_tick) if self.per_tick else 0.0


class CortexM4Controller:
    """FcpidController's interface on the emulated Cortex-M4 tick (one emulator per
    controller). Telemetry and state attributes are read from target memory after each tick;
    ``costs`` holds every tick's instruction count when counting."""

    TELEMETRY_FIELDS = FcpidController.TELEMETRY_FIELDS
    STATE_FIELDS = FcpidController.STATE_FIELDS

    def __init__(self, image: ControllerImage, count_instructions: bool = False) -> None:
        self.image = image
        self._observer_names = observer_state_names(image)
        self.cpu = CortexM4(count_instructions=count_instructions)
        status = self.cpu.load_image(image._encoded or image.to_bytes())
        if status != 0:
            raise refusal(status, "the Cortex-M4 parser")
        self._axis = self.cpu.info.address("fcpid_m4_axis")
        fields = self.cpu.field_table("controller")
        size = struct.unpack("<I", self.cpu.read(
            self.cpu.info.address("fcpid_controller_size"), 4))[0]
        names = sorted(fields, key=lambda n: fields[n][0])
        fmt, at = "<", 0
        for n in names:
            offset, width, signed = fields[n]
            fmt += f"{offset - at}x" if offset > at else ""
            fmt += _FORMATS[width, signed]
            at = offset + width
        self._layout = struct.Struct(fmt + (f"{size - at}x" if size > at else ""))
        self._names = names
        self._fields = fields
        self.costs = TickCosts()
        self._values: dict[str, int] = {}
        self._refresh()

    def _refresh(self) -> None:
        raw = self.cpu.read(self._axis, self._layout.size)
        self._values = dict(zip(self._names, self._layout.unpack(raw), strict=True))

    def __getattr__(self, name: str) -> int:
        values = self.__dict__.get("_values")
        if values is not None and name in values:
            return values[name]
        raise AttributeError(name)

    def __setattr__(self, name: str, value: Any) -> None:
        fields = self.__dict__.get("_fields")
        if fields is not None and name in fields:
            offset, width, signed = fields[name]
            self.cpu.write(self._axis + offset, struct.pack("<" + _FORMATS[width, signed], value))
            self._values[name] = value
        else:
            super().__setattr__(name, value)

    def tick(self, gyro_q31: int, mode: int, ref: int, pos_ref: int = 0,
             base_rate_q31: int = 0) -> int:
        """One control period on the target; returns the command (Q15)."""
        try:
            stack = struct.pack("<qi4x", pos_ref, base_rate_q31)
            for v in (gyro_q31, mode, ref):
                struct.pack("<i", v)
        except struct.error as exc:
            raise ValueError(f"tick input outside its C type: {exc}") from None
        before = self.cpu.instructions
        cmd = self.cpu.call("fcpid_tick", self._axis, gyro_q31, mode, ref, stack=stack)
        self.costs.per_tick.append(self.cpu.instructions - before)
        self._refresh()
        return _signed32(cmd)

    def reset(self) -> None:
        self.cpu.call("fcpid_reset", self._axis)
        self._refresh()

    def feedforward_q15(self, sign: int, speed_est_q31: int, static_ticks: int | None,
                        t_yh_q16: int) -> int:
        if static_ticks is not None and static_ticks == 0 and t_yh_q16 == 0:
            raise ZeroDivisionError("static zone with t_yh = 0")
        ticks = -1 if static_ticks is None else static_ticks
        r = self.cpu.call("fcpid_feedforward_q15", self._axis, sign, speed_est_q31, ticks,
                          stack=struct.pack("<i12x", t_yh_q16))
        return _signed32(r)

    def telemetry(self) -> dict[str, int]:
        return {name: int(self._values[name]) for name in self.TELEMETRY_FIELDS}

    def state(self) -> dict[str, int]:
        """STATE_FIELDS, then the observer's states ``obs_x0``, ... (FcpidController.state())."""
        return {name: int(self._values[name])
                for name in self.STATE_FIELDS + self._observer_names}

    @property
    def obs_x(self) -> list[int]:
        """The observer's states (FcpidController.obs_x): as many as it runs."""
        return [int(self._values[name]) for name in self._observer_names]

