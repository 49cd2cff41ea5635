"""The node in the STM32G474 build, on the emulated board, called as its CAN receive and
timer interrupts will call it: fed a drive's working life, the binary for the part sends the
Python node's frames byte for byte, and its worst control period (tick, frame handling,
telemetry, heartbeat) fits the budget at the part's clock."""

from __future__ import annotations

import random

import pytest

from firmware.stm32g4 import EmulatedG4Board
from firmware_sim.drive import boot as pyboot
from firmware_sim.drive.config import DriveConfig
from firmware_sim.drive.node import DriveNode
from firmware_sim.flash import Flash, write_provisioning
from host.params import ControllerParams
from protocol import frames as fr
from protocol.image import ControllerImage, FeatureFlag
from tests.firmware.test_node import _image, run_scenario
from tests.keys import PROVISIONING

NODE = 1
CLOCK_HZ = 168_000_000
CYCLES_PER_INSTRUCTION = 1.5
BUDGET_SHARE = 0.20
"""The issue's budget: a period's work within 20 % of 1 ms at 168 MHz."""


class BoardPair:
    """The Python node and the node of the binary for the part, on copies of one flash;
    what each sends is compared by identifier and payload (the part sends at once: its
    compute-slot delays are the CAN controller's, not the node's)."""

    def __init__(self, image: ControllerImage) -> None:
        flash = Flash(None)
        write_provisioning(flash, PROVISIONING)
        pyboot.install(flash, image.to_bytes())
        self.node = NODE
        self.sent_python: list[tuple[int, bytes, int]] = []
        python_flash, board_flash = Flash(None), Flash(None)
        python_flash.data[:] = board_flash.data[:] = flash.data
        config = DriveConfig(node_id=NODE, provisioning=PROVISIONING, serial_number="G4-0001",
                             firmware_version="fcpid-drive-c 0.1.0",
                             random_bytes=random.Random(3).randbytes)
        self.python = DriveNode(None, config,
                                lambda i, d, t: self.sent_python.append((i, bytes(d), t)),
                                flash=python_flash)
        self.board = EmulatedG4Board(board_flash, random_bytes=random.Random(3).randbytes)
        assert self.board.boot((1, NODE)).status == "ok"
        assert self.board.node_start() == 0
        self.period_instructions: list[int] = []
        self.service_periods: set[int] = set()
        """The periods in which a service request was handled (an unlock's HMAC, a written
        parameter's new image: the work the part's main loop is to take, not its
        interrupts)."""
        self._period = 0

    def _compare(self, start: int, got: list[tuple[int, bytes]]) -> list:
        expected = [(i, d) for i, d, _ in self.sent_python[start:]]
        assert got == expected
        return self.sent_python[start:]

    def frame(self, identifier: int, data: bytes, now: int) -> list:
        start = len(self.sent_python)
        before = self.board.instructions
        self.python.on_frame(identifier, data, now)
        sent = self._compare(start, self.board.node_frame(identifier, data, now))
        self._period += self.board.instructions - before
        if identifier == fr.can_id(fr.Function.SERVICE_REQUEST, NODE):
            self.service_periods.add(len(self.period_instructions))
        return sent

    def poll(self, now: int) -> None:
        start = len(self.sent_python)
        before = self.board.instructions
        self.python.poll(now)
        self._compare(start, self.board.node_poll(now))
        self._period += self.board.instructions - before
        self.period_instructions.append(self._period)  # a period ends with its timer
        self._period = 0


@pytest.fixture(scope="module")
def observer_image(reference_params: ControllerParams) -> ControllerImage:
    return _image(reference_params, FeatureFlag.fcpid_observer())


def test_the_part_runs_the_pythons_nodes_working_life_and_fits_its_budget(
        observer_image: ControllerImage) -> None:
    pair = BoardPair(observer_image)
    run_scenario(pair, random.Random(5), 360)
    control = [n for i, n in enumerate(pair.period_instructions)
               if i not in pair.service_periods]
    budget = BUDGET_SHARE * CLOCK_HZ * 1e-3 / CYCLES_PER_INSTRUCTION
    assert 500 < max(control) < budget, (max(control), budget)
    service = [pair.period_instructions[i] for i in sorted(pair.service_periods)]
    print(f"instructions per period on the part: control worst {max(control)} "
          f"({max(control) * CYCLES_PER_INSTRUCTION / (CLOCK_HZ * 1e-3):.1%} of 1 ms at 168 MHz), "
          f"median {sorted(control)[len(control) // 2]}; with a service request worst "
          f"{max(service)} ({max(service) * CYCLES_PER_INSTRUCTION / (CLOCK_HZ * 1e-3):.1%})")
    kinds = {i for i, _, _ in pair.sent_python}
    assert fr.can_id(fr.Function.TELEMETRY_D, NODE) in kinds
