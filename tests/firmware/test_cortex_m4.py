"""The C port built for a Cortex-M4 and run under the unicorn emulator: bit-exact, and what it
costs there (instructions per tick, flash, RAM)."""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import pytest
from capstone import CS_ARCH_ARM, CS_MODE_MCLASS, CS_MODE_THUMB, Cs
from capstone.arm import ARM_CC_AL, ARM_CC_INVALID
from unicorn import UC_HOOK_BLOCK, UC_HOOK_CODE

from firmware import IMAGE_STATUS_CODES
from firmware.cortex_m4 import CortexM4, CortexM4Controller
from firmware_sim.controller import FcpidController
from firmware_sim.vectors import COLUMNS, INPUT_COLUMNS, read_vector
from protocol.image import ControllerImage, parse_image
from tests.firmware.imagefuzz import mutate, python_class
from tests.keys import signed
from tools.gen_vectors import DEFAULT_OUT

VECTOR_FILES = sorted(DEFAULT_OUT.glob("*.csv"))
N_IN = len(INPUT_COLUMNS)
BUDGET_INSTRUCTIONS = 3000
"""The budget: a tick within 2 % of a 1 ms period at 168 MHz, even at 1.5 cycles an instruction."""


@pytest.mark.parametrize("path", VECTOR_FILES, ids=lambda p: p.stem)
def test_every_vector_is_bit_exact_on_the_target(path: Path) -> None:
    vec = read_vector(path)
    image = parse_image((path.parent / vec.image_name).read_bytes())
    ctl = CortexM4Controller(image, count_instructions=True)
    for row in vec.rows:
        ctl.tick(*row[1:N_IN])
        got = (*row[:N_IN],
               *(int(getattr(ctl, c.removeprefix("state_"))) for c in COLUMNS[N_IN:]))
        assert got == row, f"{path.name} tick {row[0]}: " + ", ".join(
            f"{c}: {e} != {g}" for c, e, g in zip(COLUMNS, row, got, strict=True) if e != g)
    assert 100 < ctl.costs.max <= BUDGET_INSTRUCTIONS
    memory = ctl.cpu.memory()
    assert 0 < memory.stack_bytes < 1024 and memory.data_bytes + memory.bss_bytes < 1024
    assert 1000 < memory.text_bytes < 16 * 1024


def test_block_counts_equal_the_instructions_executed_plus_skipped_it_slots(
        fcpid_image: ControllerImage) -> None:
    """The cheap count (per translation block) against a hook on every instruction: they
    differ exactly by conditional instructions of IT blocks whose condition failed (issued as
    no-ops by the core, not reported as executed by the emulator)."""
    ctl = CortexM4Controller(fcpid_image, count_instructions=True)
    cpu = ctl.cpu
    executed: list[int] = []
    start, size = cpu.info.sections[".text"]
    cpu.uc.hook_add(UC_HOOK_CODE, lambda uc, address, s, u: executed.append(address),
                    begin=start, end=start + size - 1)
    blocks: list[tuple[int, int]] = []
    cpu.uc.hook_add(UC_HOOK_BLOCK, lambda uc, address, s, u: blocks.append((address, s)),
                    begin=start, end=start + size - 1)
    cs = Cs(CS_ARCH_ARM, CS_MODE_THUMB | CS_MODE_MCLASS)
    cs.detail = True
    page = cpu.uc.ctl_get_page_size()
    vec = read_vector(DEFAULT_OUT / "fcpid__reversals.csv")
    for row in vec.rows[:120]:
        executed.clear()
        blocks.clear()
        ctl.tick(*row[1:N_IN])
        issued = [i for a, s in blocks for i in cs.disasm(cpu.read(a, s), a)]
        assert ctl.costs.per_tick[-1] == len(issued)
        # a block that falls through into the next page: the emulator starts a new block at
        # the page's first instruction and does not report that instruction to the code hook
        fall_through = {a for (p, n), (a, _) in itertools.pairwise(blocks)
                        if p + n == a and a % page == 0}
        remaining = list(executed)
        for insn in issued:
            if remaining and remaining[0] == insn.address:
                remaining.pop(0)
            elif insn.address not in fall_through:
                # not reported as executed: must be a condition-failed IT slot
                assert insn.cc not in (ARM_CC_AL, ARM_CC_INVALID), insn.mnemonic
        assert not remaining


def test_drop_in_interface_on_the_target(fcpid_image: ControllerImage) -> None:
    py, m4 = FcpidController(fcpid_image), CortexM4Controller(fcpid_image)
    ref = fcpid_image.header.scalings.speed_to_q31(0.01)
    for _ in range(20):
        assert m4.tick(ref // 2, 1, ref, 0, -ref // 3) == py.tick(ref // 2, 1, ref, 0, -ref // 3)
        assert m4.telemetry() == py.telemetry()
    for ctl in (py, m4):
        ctl.theta = -987_654_321
        ctl.reset()
    assert m4.state() == py.state() and m4.theta == -987_654_321
    for args in ((1, ref, None, 0), (-1, -ref, 3, 20 << 16), (1, 2**31 - 1, 0, 1 << 16)):
        assert m4.feedforward_q15(*args) == py.feedforward_q15(*args), args
    with pytest.raises(ValueError, match="outside its C type"):
        m4.tick(0, 1, 2**31)


def test_target_parser_refuses_as_python() -> None:
    cpu = CortexM4(count_instructions=False)
    rng = random.Random(4)
    seen = set()
    for name in ("tight", "presliding_tight", "observer_zoh"):
        unsigned = (DEFAULT_OUT / f"{name}.fcpimg").read_bytes()
        for data in (unsigned, signed(unsigned)):
            for _ in range(30):
                damaged = mutate(data, rng)
                expected = python_class(damaged)
                seen.add(expected)
                assert IMAGE_STATUS_CODES[cpu.load_image(damaged)] == expected
            assert cpu.load_image(data) == 0
    assert len(seen) >= 5


def test_the_cost_table_covers_every_image_and_all_of_the_code() -> None:
    """tools/firmware_costs.py: one row per vector image; its code breakdown leaves out
    nothing of .text but the vector table and alignment."""
    from tools.firmware_costs import IMAGES, code_breakdown

    assert set(IMAGES) == {p.stem for p in DEFAULT_OUT.glob("*.fcpimg")}
    text = CortexM4(count_instructions=False).memory().text_bytes
    assert 0 <= text - sum(code_breakdown().values()) <= 64
