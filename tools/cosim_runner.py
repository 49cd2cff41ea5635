"""The experiments' segment lists on the lockstep co-simulation, for calibration and batch
studies: the drive's own sequencer code feeds the controller image and the plant directly, no
bus. Gives the same :class:`host.sequence.RunTrace` as the bus runner."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from firmware_sim.cosim import CoSimulation  # noqa: E402
from firmware_sim.drive.sequencer import Sequencer, Step  # noqa: E402
from firmware_sim.platform.config import PlatformConfig  # noqa: E402
from host.sequence import Rig, RunTrace  # noqa: E402
from protocol.image import ControllerImage  # noqa: E402
from protocol.uds import SegmentFlag, SegmentSpec  # noqa: E402


class CosimSequenceRunner:
    """The drive's sequencer feeding the controller image and plant directly (no bus)."""

    def __init__(self, image: ControllerImage, platform: PlatformConfig, seed: int = 0,
                 friction_scale: float = 1.0, oracle: bool = False) -> None:
        self.image = image
        self.platform = platform
        self.rig = Rig(seed, friction_scale, oracle=oracle)
        self.period_s = image.header.scalings.period_s
        self.sim_ticks = 0

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace:
        cfg = self.platform.with_seed(self.rig.next_seed())
        cfg = cfg.with_friction(drift=cfg.friction.drift * self.rig.friction_scale)
        if not base_motion:
            cfg = cfg.with_base("none")
        sim = CoSimulation(self.image, cfg, oracle=self.rig.oracle)
        seq = Sequencer()
        seq.start(tuple(Step(s.mode, s.duration_ticks, s.start,
                             s.start if s.end is None else s.end,
                             bool(s.flags & SegmentFlag.STOP_ON_MOTION))
                        for s in segments), 0, 0)
        total = sum(s.duration_ticks for s in segments)

        def reference(n: int) -> tuple[int, int, int]:
            return seq.next_reference()

        trace = sim.run(total, reference)
        self.sim_ticks += total
        scal = self.image.header.scalings
        return RunTrace(reference_rad_s=trace["r_rad_s"], measured_rad_s=trace["gyro_rad_s"],
                        command_nm=trace["cmd_nm"], feedforward_nm=trace["ff_nm"],
                        period_s=scal.period_s, inertial_angle_rad=trace["inertial_angle_rad"],
                        base_angle_rad=trace["base_angle_rad"],
                        encoder_counts=(trace["encoder_counts"] - trace["encoder_counts"][0]
                                        ).astype(np.int64))
