"""Drive-side sequences on the lockstep co-simulation: experiments, identification, campaigns.

Layering (docs/architecture.md §2): the host reaches a drive through its services, and
imports ``firmware_sim`` only where it starts an emulator or runs the tick in-process (the
modules listed there). This module is one of them: it starts the *co-simulation*
(:mod:`firmware_sim.cosim`), the same controller image and plant in lockstep without the bus,
for batch work that would take hours over the bus (``fcpid campaign``,
``tools/calibrate.py``, ``tools/seed_spread.py``). The drive's own sequencer code
(:mod:`firmware_sim.drive.sequencer`) feeds it, stop-on-motion included, so a segment list
runs as on the drive and gives the same :class:`RunTrace` as the bus runner
(:class:`host.sequence.BusSequenceRunner`): the exact values the drive computed, where the bus
carries them at telemetry resolution. Every :meth:`CosimSequenceRunner.run` starts from a
restarted axis with the rig's next seed, as the emulator's rig does.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from firmware_sim.cosim import CoSimulation
from firmware_sim.drive.node import DEFAULT_MOTION_THRESHOLD_RAD_S
from firmware_sim.drive.sequencer import Sequencer, Step
from firmware_sim.platform.config import PlatformConfig
from host.identification.identifier import Identifier
from host.identification.options import MOTION_THRESHOLD_RAD_S, IdentifyOptions
from host.identification.result import Identification
from host.sequence import Rig, RunTrace
from protocol.image import ControllerImage
from protocol.uds import SegmentFlag, SegmentSpec


class CosimSequenceRunner:
    """The drive's sequencer feeding the controller image and plant directly (no bus)."""

    def __init__(self, image: ControllerImage, platform: PlatformConfig, seed: int = 0,
                 friction_scale: float = 1.0, oracle: bool = False) -> None:
        self.image = image
        self.platform = platform
        self.rig = Rig(seed, friction_scale, oracle=oracle)
        self.period_s = image.header.scalings.period_s
        self.sim_ticks = 0
        self.motion_threshold_q31 = image.header.scalings.speed_to_q31(
            DEFAULT_MOTION_THRESHOLD_RAD_S)
        """Stop-on-motion segments end when |gyro| exceeds this (Q31), as the drive's DID
        MOTION_THRESHOLD sets it; the drive's default until changed."""

    def run(self, segments: list[SegmentSpec], base_motion: bool = False) -> RunTrace:
        """Run ``segments`` from a restarted axis; the trace has one row per tick the
        sequencer ran (fewer than the segments' total when a stop-on-motion segment ended
        early)."""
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
        trace = sim.run_sequence(seq, self.motion_threshold_q31, total)
        # a stop-on-motion segment that ends on the last segment disables the drive on that
        # tick without counting it: the sequence is the ticks it ran
        count = seq.ticks_run
        self.sim_ticks += count
        scal = self.image.header.scalings

        def column(name: str) -> np.ndarray:
            return trace[name][:count]

        counts = column("encoder_counts")
        # the friction compensation as telemetry A carries it: look-up plus observer
        compensation = column("ff_nm") + column("observer_nm")
        return RunTrace(reference_rad_s=column("r_rad_s"), measured_rad_s=column("gyro_rad_s"),
                        command_nm=column("cmd_nm"), feedforward_nm=compensation,
                        friction_nm=column("friction_nm"),
                        period_s=scal.period_s, inertial_angle_rad=column("inertial_angle_rad"),
                        base_angle_rad=column("base_angle_rad"),
                        encoder_counts=(counts - counts[0]).astype(np.int64))


def identify_on_cosim(factory: ControllerImage, platform: PlatformConfig,
                      options: IdentifyOptions | None = None, seed: int = 1,
                      progress: Callable[[str, float], None] | None = None) -> Identification:
    """``fcpid identify``'s tests and fits
    (:class:`~host.identification.identifier.Identifier`) on the co-simulation of
    ``platform`` with the ``factory`` image (the tuned PID baseline), the runs seeded from
    ``seed`` as the emulator's rig seeds them. Returns the same result as
    :func:`host.identification.identifier.identify`."""
    runner = CosimSequenceRunner(factory, platform, seed=seed)
    runner.motion_threshold_q31 = factory.header.scalings.speed_to_q31(MOTION_THRESHOLD_RAD_S)
    identifier = Identifier(runner, factory.header.scalings,
                            2.0 * math.pi / platform.encoder.counts_per_rev,
                            options or IdentifyOptions(), progress)
    return identifier.report(identifier.measure())
