"""The paper's experiments against a drive over the bus: PID against FCPID, ablation.

A :class:`DriveLab` holds one drive session. It switches the controller by writing the image's
``flags`` coefficient (extended session, security access, with the axis disabled), so PID,
FCPID and every ablation run the same gains and friction tables, and it runs each experiment
as a drive-side sequence (:mod:`host.experiments`). Results are JSON-ready dicts in the units
their keys name; a figure that cannot be determined is ``None`` with a ``…_reason`` beside it.
:func:`run_experiment` gives them on any runner (the co-simulation's too: ``fcpid campaign``).
:func:`lab_on_bus` and :func:`lab_on_emulator` set a lab up the way ``fcpid experiment`` does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from host import experiments as ex
from host.client import DriveClient
from host.sequence import BusSequenceRunner, Rig, RunTrace, detect_rig
from protocol.image import FEATURE_PRESETS, FeatureFlag
from protocol.scaling import Scalings

if TYPE_CHECKING:
    import can

    from firmware_sim.platform.config import PlatformConfig

CONTROLLERS = FEATURE_PRESETS


def result_key(name: str) -> str:
    """The JSON key of a controller's results: its name with ``_`` for ``-``."""
    return name.replace("-", "_")
ORACLE = "oracle"
"""Not a controller: the PID baseline with the emulator's rig adding the plant's own friction
of the previous control period to every command (RigFlag.ORACLE). The bound for any friction
compensation; only the emulator can give it."""
ORACLE_FEATURES = FeatureFlag.pid_baseline()


def controller_setup(name: str) -> tuple[FeatureFlag, bool]:
    """A ``--controller`` name -> (the image flags it runs, whether the rig's oracle runs)."""
    if name == ORACLE:
        return ORACLE_FEATURES, True
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (one of "
                         f"{', '.join([*CONTROLLERS, ORACLE])})")
    return CONTROLLERS[name], False
ABLATIONS: dict[str, FeatureFlag] = {
    "feed-forward": FeatureFlag.FEEDFORWARD,
    "static zone": FeatureFlag.STATIC_ZONE,
    "pre-sliding feed-forward": FeatureFlag.PRESLIDING,
    "base rate after G_q": FeatureFlag.BASE_DIRECT,
    "variable integral": FeatureFlag.VARIABLE_INTEGRAL,
    "incomplete derivative": FeatureFlag.INCOMPLETE_DERIVATIVE,
    "acceleration feedback": FeatureFlag.ACCEL_FEEDBACK,
    "base-relative feed-forward speed": FeatureFlag.BASE_RELATIVE,
    "friction observer": FeatureFlag.OBSERVER,
}
"""FCPID with each addition removed in turn (removing the feed-forward removes the static
zone and the base-relative speed with it: both act only through it)."""
EXPERIMENTS = ("square", "ramp", "isolation")

Progress = Callable[[str], None]


@dataclass
class Plan:
    """How thoroughly to run (the demo's defaults are the issue's definitions)."""

    square_periods: int = ex.SQUARE_PERIODS
    ramp_resolution: float = ex.RAMP_RESOLUTION
    ramp_duration_s: float = ex.RAMP_DURATION_S
    isolation_base_hz: float = ex.ISOLATION_BASE_HZ
    isolation_periods: int = ex.ISOLATION_PERIODS


def square_figures(runner: ex.Runner, scalings: Scalings, plan: Plan
                   ) -> tuple[dict[str, Any], RunTrace]:
    """Exp. 1: (figures, trace)."""
    metrics, run = ex.square_wave(runner, scalings, plan.square_periods)
    return metrics.as_json(), run


def ramp_figures(runner: ex.Runner, scalings: Scalings, plan: Plan,
                 progress: Progress = lambda text: None
                 ) -> tuple[dict[str, Any], ex.SmoothSpeedSearch]:
    """Exp. 2: (figures, the search). A search smooth down to its floor gives no figure but
    ``lowest_smooth_speed_at_most_deg_s``, the floor."""
    search = ex.lowest_smooth_speed(
        runner, scalings, resolution=plan.ramp_resolution, duration_s=plan.ramp_duration_s,
        on_try=lambda v: progress(f"slope tracking at {v:.4g} °/s"))
    doc: dict[str, Any] = {"lowest_smooth_speed_deg_s": None}
    floor = ex.RAMP_SEARCH_DEG_S[0]
    if search.lowest_deg_s is not None and search.lowest_deg_s > floor:
        doc["lowest_smooth_speed_deg_s"] = search.lowest_deg_s
    elif search.lowest_deg_s is not None:
        doc["lowest_smooth_speed_reason"] = (
            f"smooth at every speed tried, down to the search floor {floor} °/s: the "
            f"lowest smooth speed is at most {floor} °/s, below the range searched")
        doc["lowest_smooth_speed_at_most_deg_s"] = floor
    else:
        doc["lowest_smooth_speed_reason"] = search.reason
    doc["max_error_arcsec_by_speed_deg_s"] = {f"{v:.5g}": e for v, e in
                                              sorted(search.tried.items())}
    doc["rough_speeds_deg_s"] = search.rough_deg_s
    return doc, search


def isolation_figures(runner: ex.Runner, scalings: Scalings, plan: Plan
                      ) -> tuple[dict[str, Any], ex.IsolationResult]:
    """Exp. 3: (figures, result)."""
    result = ex.isolation(runner, scalings, plan.isolation_base_hz, plan.isolation_periods)
    return {"max_error_deg": math.degrees(result.max_error_rad),
            "isolation_db": result.isolation_db,
            "base_amplitude_deg": math.degrees(result.base_amplitude_rad)}, result


def run_experiment(experiment: str, runner: ex.Runner, scalings: Scalings, plan: Plan,
                   progress: Progress = lambda text: None) -> tuple[dict[str, Any], Any]:
    """One of :data:`EXPERIMENTS` on ``runner``: (JSON figures, traces for the plots)."""
    if experiment == "square":
        return square_figures(runner, scalings, plan)
    if experiment == "ramp":
        return ramp_figures(runner, scalings, plan, progress)
    if experiment == "isolation":
        return isolation_figures(runner, scalings, plan)
    raise ValueError(f"unknown experiment {experiment!r} (one of {', '.join(EXPERIMENTS)})")


@dataclass
class DriveLab:
    """Experiments on one drive; ``rig`` is the emulator's (None on a real drive)."""

    client: DriveClient
    rig: Rig | None
    plan: Plan = field(default_factory=Plan)
    progress: Progress = field(default=lambda text: None)

    def __post_init__(self) -> None:
        self.runner = BusSequenceRunner(self.client, self.rig)
        self.scalings = self.client.image_header().scalings
        self.features: FeatureFlag | None = None

    @property
    def sim_time_s(self) -> float:
        return self.runner.sim_ticks * self.scalings.period_s

    def close(self) -> None:
        self.client.disable()
        self.runner.close()

    def use_features(self, features: FeatureFlag) -> None:
        """Switch the drive's controller (same image, other ``flags``) and enable it."""
        if features != self.features:
            self.client.disable()
            self.client.extended_session(unlock=True)
            self.client.write_parameter("flags", int(features))
            self.features = features
        self.client.enable()

    def run(self, experiment: str, features: FeatureFlag, oracle: bool = False
            ) -> tuple[dict[str, Any], Any]:
        """One experiment with one controller: (JSON figures, traces for the plots).
        ``oracle``: the rig adds the plant's friction to the commands (emulator only)."""
        if experiment not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {experiment!r} (one of "
                             f"{', '.join(EXPERIMENTS)})")
        if experiment != "square" and self.rig is None:
            raise ValueError(f"{experiment} is judged on the true inertial angle, which only "
                             "the emulator's rig provides (RIG_TRUTH); on this bus only "
                             "'square' can run")
        if oracle and self.rig is None:
            raise ValueError("the oracle compensation adds the plant's own friction, which "
                             "only the emulator knows: it needs the emulator's rig, and this "
                             "bus has none")
        self.use_features(features)
        if self.rig is not None:
            self.rig.oracle = oracle
        try:
            return run_experiment(experiment, self.runner, self.scalings, self.plan,
                                  self.progress)
        finally:
            if self.rig is not None:
                self.rig.oracle = False

    def run_controller(self, experiment: str, name: str) -> tuple[dict[str, Any], Any]:
        """One experiment with a named controller (``pid``, ``fcpid`` or ``oracle``)."""
        features, oracle = controller_setup(name)
        return self.run(experiment, features, oracle)

    def ablation(self, experiment: str, preset: str = "fcpid") -> dict[str, dict[str, Any]]:
        """A preset (``fcpid``, ``fcpid-presliding`` or ``fcpid-observer``), then the preset
        with each of its additions removed in turn (the rows of ABLATIONS it has)."""
        features = CONTROLLERS[preset]
        rows = {}
        for name, flag in ((f"none ({preset})", FeatureFlag(0)), *ABLATIONS.items()):
            if flag and not features & flag:
                continue
            self.progress(f"ablation: {preset} {experiment} without {name}")
            rows[name], _ = self.run(experiment, features & ~flag)
        return rows


def lab_on_bus(stack: ExitStack, bus: can.BusABC, node: int, access_secret: bytes,
               image: bytes | None = None, image_name: str = "the image", seed: int = 1,
               say: Callable[[str], None] = print) -> DriveLab:
    """A lab on drive ``node`` of ``bus``, after flashing ``image`` into it when one is given;
    with the emulator's rig when the bus carries one (else runs start at once, without the
    true angle). ``stack`` closes the lab and the drive session; ``say`` gets progress lines."""
    from host.flash import flash_image

    client = stack.enter_context(DriveClient(bus, node, access_secret=access_secret,
                                             timeout_s=5.0))
    if image is not None:
        say(f"flashing {image_name}…")
        flash_image(client, image)
    rig = Rig(seed=seed) if detect_rig(client) else None
    if rig is None:
        say("no emulator rig on this bus: runs start at once, no true angle")
    lab = DriveLab(client, rig)
    stack.callback(lab.close)
    return lab


def lab_on_emulator(stack: ExitStack, platform: PlatformConfig, node: int,
                    image: bytes | None = None, params_path: str | Path | None = None,
                    seed: int = 1, say: Callable[[str], None] = print) -> DriveLab:
    """A lab on an embedded emulator of ``platform`` running ``image``, or by default the
    image of ``params_path`` (the Table 1 file by default) with its speed loop tuned on the
    platform by critical proportioning. ``stack`` stops the emulator and closes the lab."""
    from host.image_builder import build_controller_image
    from host.params import REFERENCE_PARAMS, load_params
    from protocol.image import parse_image
    from workbench.cosim_tuning import ziegler_nichols
    from workbench.embedded import EmbeddedEmulator

    if image is not None:
        controller = parse_image(image)
    else:
        say("tuning the embedded emulator's speed loop (critical proportioning)…")
        params = load_params(params_path if params_path is not None else REFERENCE_PARAMS)
        controller = build_controller_image(ziegler_nichols(params, platform).params)
    emulator = stack.enter_context(EmbeddedEmulator(platform, {node: controller}))
    client = stack.enter_context(emulator.client(node))
    lab = DriveLab(client, Rig(seed=seed))
    stack.callback(lab.close)
    return lab
