"""``fcpid tune``: critical proportioning on a drive, through its services and telemetry.

The method is :func:`host.tuning.critical_proportioning`; here each trial is run the way a
servo engineer does it on the hardware: the trial's gains and feature flags are written into
the drive (extended session, security access, axis disabled), the axis is enabled and the
trial's speed programme runs on the drive's sequencer; the measured speed comes back in the
telemetry of exactly those ticks (:class:`host.sequence.BusSequenceRunner`). With the
emulator's rig every trial starts from a restarted axis, as the co-simulation's trials do;
on a real drive they start where the last one left the axis, in alternating directions so the
travel stays small.

Afterwards the drive gets back its own coefficients, or with ``write`` the tuned gains (Kp,
Ki, Kd, the derivative filter, G_q, the position gain): live until the drive resets; build and
flash an image from the written params TOML to keep them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from host.client import DriveClient, DriveError
from host.image_builder import build_controller_image
from host.params import ControllerParams
from host.sequence import BusSequenceRunner, Rig
from host.tuning import BISECTION_STEPS, DEFAULT_RULE, TuningResult, critical_proportioning
from protocol.image import ControllerCoefficients, FeatureFlag
from protocol.uds import SegmentSpec

TRIAL_PARAMETERS = ("flags", "kp_q23", "ki_t_q23", "kd_t_q23", "deriv_beta_q31")
"""What a trial sets: the P-only loop, or the tuned PID baseline for the G_q step."""
TUNED_PARAMETERS = ("kp_q23", "ki_t_q23", "kd_t_q23", "deriv_beta_q31", "gq_beta_q31",
                    "kpos_t_q31")
"""What tuning decides, and ``write`` leaves in the drive."""


def _check_scalings(client: DriveClient, params: ControllerParams) -> None:
    """The drive's image and ``params`` must agree on what the integers mean."""
    drive = client.image_header()
    ours = build_controller_image(params).header
    for field, unit, scale in (("speed_fs_urad_s", "rad/s", 1e-6), ("torque_fs_unm", "N·m", 1e-6),
                               ("period_ns", "s", 1e-9)):
        theirs, mine = getattr(drive, field), getattr(ours, field)
        if theirs != mine:
            raise ValueError(f"the params file says {field.rsplit('_', 1)[0]} {mine * scale:g} "
                             f"{unit}, the drive's image {theirs * scale:g} {unit}: give the "
                             "params the drive's image was built from (--params)")


class DriveTrials:
    """:class:`host.tuning.Trials` on a drive over the bus."""

    def __init__(self, client: DriveClient, params: ControllerParams, rig: Rig | None,
                 progress: Callable[[str], None] | None = None) -> None:
        _check_scalings(client, params)
        self.client = client
        self.rig = rig
        self.progress = progress or (lambda text: None)
        touched = dict.fromkeys((*TRIAL_PARAMETERS, *TUNED_PARAMETERS))
        self.original = {name: client.read_parameter(name) for name in touched}
        """The drive's coefficients before tuning, restored by :meth:`finish`."""
        self.current = dict(self.original)
        self.runner = BusSequenceRunner(client, rig)
        self.trials = 0
        self._sign = 1

    @property
    def sim_time_s(self) -> float:
        return self.runner.sim_ticks * self.runner.period_s

    def _set(self, values: dict[str, int]) -> None:
        """Write the coefficients that differ from the drive's (axis disabled first)."""
        changed = {name: v for name, v in values.items() if self.current[name] != v}
        if not changed:
            return
        self.client.disable()
        self.client.extended_session(unlock=True)
        for name, value in changed.items():
            self.client.write_parameter(name, value)
            self.current[name] = value

    def run(self, params: ControllerParams, segments: list[SegmentSpec]) -> np.ndarray:
        coefficients = build_controller_image(params).coefficients
        self._set({name: _coefficient(coefficients, name) for name in TRIAL_PARAMETERS})
        self.trials += 1
        self.progress(f"trial {self.trials}: Kp {params.kp:.4g} N·m·s/rad"
                      + ("" if params.ki == 0 else f", Ki {params.ki:.4g}, Kd {params.kd:.4g}"))
        sign = 1
        if self.rig is None:  # no restart between trials: alternate, so the axis stays near
            sign, self._sign = self._sign, -self._sign
            segments = [replace(s, start=-s.start, end=None if s.end is None else -s.end)
                        for s in segments] if sign < 0 else segments
        self.client.enable()
        return self.runner.run(segments).measured_rad_s * sign

    def finish(self, tuned: ControllerParams | None = None,
               flags: FeatureFlag | None = None) -> None:
        """Leave the drive disabled with its own coefficients, or with ``tuned``'s gains (and
        ``flags``, if given, as its controller's feature flags)."""
        values = dict(self.original)
        if tuned is not None:
            coefficients = build_controller_image(tuned).coefficients
            values.update({name: _coefficient(coefficients, name) for name in TUNED_PARAMETERS})
        if flags is not None:
            values["flags"] = int(flags)
        try:
            self._set(values)
        finally:
            self.client.disable()
            self.runner.close()


def _coefficient(coefficients: ControllerCoefficients, name: str) -> int:
    return int(getattr(coefficients, name))


def tune_drive(client: DriveClient, params: ControllerParams, rig: Rig | None = None,
               rule: str = DEFAULT_RULE, write: bool = False, flags: FeatureFlag | None = None,
               progress: Callable[[str], None] | None = None,
               iterations: int = BISECTION_STEPS) -> tuple[TuningResult, dict[str, Any]]:
    """Tune the drive's speed loop; returns the result and its JSON document. ``params``: the
    drive's other settings (scalings, limits, friction); ``write``: leave the tuned gains in
    the drive (with ``flags`` as its feature flags, if given); ``iterations``: bisection
    steps of the ultimate-gain search."""
    start = time.monotonic()
    trials = DriveTrials(client, params, rig, progress)
    result = None
    try:
        result = critical_proportioning(trials, params, rule, iterations)
    except RuntimeError as exc:
        if isinstance(exc, DriveError):
            raise
        raise DriveError(f"tuning: {exc}") from None
    finally:
        trials.finish(result.params if (write and result is not None) else None,
                      flags if write else None)
    return result, tuning_document(result, rule, trials.trials, trials.sim_time_s,
                                   time.monotonic() - start, write)


def tuning_document(result: TuningResult, rule: str, trials: int, sim_time_s: float,
                    elapsed_s: float, written: bool) -> dict[str, Any]:
    """The JSON of ``fcpid tune`` (SI units in the key names)."""
    p = result.params
    return {"rule": rule, "speed_ultimate_gain_nm_s_per_rad": result.speed.gain,
            "speed_ultimate_period_s": result.speed.period_s,
            "loop_bandwidth_hz": result.loop_bandwidth_hz,
            "kp": p.kp, "ki": p.ki, "kd": p.kd, "t_f": p.t_f, "kpos": p.kpos,
            "trials": trials, "sim_time_s": sim_time_s, "elapsed_s": elapsed_s,
            "written": written}


def tuning_figures(result: TuningResult) -> dict[str, float]:
    """The figures a tuning is compared by, under the keys of its JSON document: ultimate
    gain (N·m·s/rad) and period (s), loop bandwidth (Hz), and the gains (SI units)."""
    p = result.params
    return {"speed_ultimate_gain_nm_s_per_rad": result.speed.gain,
            "speed_ultimate_period_s": result.speed.period_s,
            "loop_bandwidth_hz": result.loop_bandwidth_hz,
            "kp": p.kp, "ki": p.ki, "kd": p.kd, "kpos": p.kpos}


def compare(tuned: dict[str, Any], reference: TuningResult) -> dict[str, float]:
    """Relative difference (%) of each tuned figure from ``reference`` (in-process tuning)."""
    return {key: 100.0 * (tuned[key] - value) / value
            for key, value in tuning_figures(reference).items()}
