"""``fcpid demo``: the whole job, from an unknown axis to the report, on the embedded emulator
or on a drive reached over a bus (``fcpid demo -i socketcand ...`` against ``fcpid sim``).

1. The drive runs a factory image (the Table 1 file's placeholder gains); critical
   proportioning over the bus (``host.tune``, as ``fcpid tune --write``) commissions its
   speed loop and leaves the PID baseline with the tuned gains in it.
2. Identification over the bus (``host.identification``) gives the friction and the static zone.
3. The FCPID image built from it is signed with the emulator's fresh key and flashed over the
   bus (``host.flash``).
4. The three experiments of §5 run for PID and FCPID (same image, ``flags`` switched).
5. ``report.md``, ``report.html``, ``report.json`` and the plots go to the output directory.
   If anything fails, what was measured until then goes to ``partial.json`` with the error.

Every sequence runs armed against a rig restart (:mod:`host.sequence`), so the same seed gives
the same JSON apart from ``elapsed_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can

from firmware_sim.flash import Flash
from firmware_sim.platform.config import PlatformConfig
from host.client import DriveClient, DriveError
from host.experiments import square_segments
from host.flash import await_confirmation, flash_image
from host.identification.identifier import identify
from host.identification.options import IdentifyOptions
from host.identification.pipeline import Commissioned, IdentificationError, commission
from host.identification.report import identified_toml, public_report
from host.identification.result import Identification
from host.image_builder import build_controller_image
from host.jsonio import write_atomically, write_json
from host.params import ControllerParams
from host.report import plot_friction_estimate, report_html, report_markdown, write_plots
from host.sequence import Rig, RunTrace, detect_rig
from host.tune import tune_drive
from host.tuning import BISECTION_STEPS
from protocol.image import FeatureFlag
from workbench.cosim_runner import CosimSequenceRunner
from workbench.embedded import CLIENT_TIMEOUT_S, EmbeddedEmulator
from workbench.platform_truth import identification_truth
from workbench.study import CONTROLLERS, EXPERIMENTS, ORACLE, DriveLab, Plan, result_key

Progress = Callable[[str, float], None]
"""(what is running, overall fraction done 0..1)."""

STEP_WEIGHTS = {"tune": 0.12, "identify": 0.22, "flash": 0.02, "square": 0.05, "ramp": 0.46,
                "isolation": 0.10, "report": 0.03}
"""Share of the demo's wall time per step (measured), for the progress bar."""


@dataclass
class DemoOptions:
    seed: int = 1
    node: int = 1
    identify: IdentifyOptions = field(default_factory=IdentifyOptions)
    plan: Plan = field(default_factory=Plan)
    tuning_steps: int = BISECTION_STEPS
    """Bisection steps of the ultimate-gain search (host.tuning)."""


def quick_options(seed: int = 1) -> DemoOptions:
    """A shortened demo (for the test suite): a coarser ultimate-gain search (1 %), one
    breakaway ramp per direction, fewer sweep points (none below 1 mrad/s, where the
    reference's memory needs the most time; one pass, each point long enough for its 2 mrad,
    no re-runs), a coarse ramp search, two square periods, a short isolation run."""
    ident = IdentifyOptions(repeats=1, segment_s=0.5,
                            stribeck_speeds_rad_s=(1e-3, 2e-3, 4e-3, 1e-2, 3e-2),
                            segment_travel_rad=0.008, sweep_rounds=0,
                            linear_speeds_rad_s=(0.1, 0.3, 0.6, 1.0),
                            startup_speeds_rad_s=(0.001, 0.004))
    return DemoOptions(seed=seed, identify=ident,
                       plan=Plan(square_periods=3, ramp_resolution=1.0, ramp_duration_s=3.0,
                                 isolation_periods=2), tuning_steps=6)


class _Steps:
    """The demo's progress: each step's share of the bar (STEP_WEIGHTS) after the last's."""

    def __init__(self, say: Progress) -> None:
        self.say, self.done = say, 0.0

    def step(self, name: str) -> Callable[[str], None]:
        base, self.done = self.done, self.done + STEP_WEIGHTS[name]
        return lambda text: self.say(f"{name}: {text}", base)


def run_demo(platform: PlatformConfig, base_params: ControllerParams, options: DemoOptions,
             out_dir: Path, progress: Progress | None = None,
             bus: can.BusABC | None = None, keys: str | None = None) -> dict[str, Any]:
    """Run everything; writes the report files into ``out_dir`` and returns the JSON. With
    ``bus``, on drive ``options.node`` there (it needs flash, and the emulator's rig for the
    experiments judged on the true angle) instead of the embedded emulator; ``keys`` names
    that drive's key directory (``--keys``, else $FCPID_KEYS)."""
    say = progress or (lambda text, fraction: None)
    start = time.monotonic()
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = _Steps(say)
    document: dict[str, Any] = {"seed": options.seed}
    traces: dict[str, dict[str, Any]] = {}
    try:
        with ExitStack() as stack:
            client, rig, sign = _drive(stack, platform, base_params, options, bus, keys)
            if rig is None:
                raise DriveError("no emulator rig on this bus: the demo's slope tracking and "
                                 "isolation are judged on the true angle only it provides "
                                 "(use fcpid tune, identify, flash and experiment square)")
            commissioned = _commission(client, rig, platform, base_params, options, steps,
                                       document, embedded=bus is None)
            params = commissioned.params
            write_atomically(out_dir / "params.toml", identified_toml(params))
            image_bytes = commissioned.image().to_bytes()
            write_atomically(out_dir / "fcpid.fcpimg", image_bytes)
            document["flash"] = _flash(client, image_bytes, sign, steps.step("flash"))
            lab_s = _experiments(DriveLab(client, rig, options.plan), steps, document, traces)
            sim_s = commissioned.identification.report["sim_time_s"] + (
                lab_s + document["tuning"]["sim_time_s"])
    except BaseException as exc:
        # nothing measured is lost: what finished goes to partial.json with the error
        document["error"] = f"{type(exc).__name__}: {exc}"
        document["elapsed_s"] = time.monotonic() - start
        write_json(str(out_dir / "partial.json"), document)
        raise
    document["sim_time_s"] = sim_s
    steps.step("report")("plots")
    document = {key: document[key] for key in ("tuning", "identification", *EXPERIMENTS,
                                               "flash", "seed", "sim_time_s")}
    plots = write_plots(traces, out_dir)
    if bus is None:
        plots.append(plot_friction_estimate(
            observer_friction_run(params, platform, options), result_key(OBSERVER_PRESET),
            out_dir / f"friction_estimate_{result_key(OBSERVER_PRESET)}.png"))
    document["elapsed_s"] = time.monotonic() - start
    markdown = report_markdown(document, plots)
    write_atomically(out_dir / "report.md", markdown)
    write_atomically(out_dir / "report.html", report_html(markdown, out_dir))
    say("done", 1.0)
    return document


def _commission(client: DriveClient, rig: Rig, platform: PlatformConfig,
                base_params: ControllerParams, options: DemoOptions, steps: _Steps,
                document: dict[str, Any], embedded: bool) -> Commissioned:
    """Tune the drive's speed loop (the gains written to it) and identify the axis
    (:func:`host.identification.pipeline.commission`); ``document`` gets ``tuning`` and
    ``identification`` as each finishes, a failed identification's too (DriveError)."""

    def tune(params: ControllerParams) -> ControllerParams:
        tell = steps.step("tune")
        tell("critical proportioning")
        tuned, document["tuning"] = tune_drive(client, params, rig, write=True,
                                               flags=FeatureFlag.pid_baseline(),
                                               progress=tell, iterations=options.tuning_steps)
        document["tuning"].pop("elapsed_s")
        return tuned.params

    def identify_drive(_tuned: ControllerParams) -> Identification:
        tell = steps.step("identify")
        return identify(client, options.identify,
                        progress=lambda text, fraction: tell(text), rig=rig)

    def record(result: Identification) -> None:
        result.report["source"] = "embedded emulator" if embedded else client.bus.channel_info
        result.report["options"] = asdict(options.identify)
        document["identification"] = {k: v for k, v in public_report(result).items()
                                      if k != "elapsed_s"}

    try:
        commissioned = commission(base_params, identify_drive, tune,
                                  truth=identification_truth(platform) if embedded else None)
    except IdentificationError as exc:
        record(exc.result)
        raise DriveError(str(exc)) from exc
    record(commissioned.identification)
    return commissioned


def _flash(client: DriveClient, image_bytes: bytes, sign: Signer, tell: Callable[[str], None]
           ) -> dict[str, Any]:
    """Flash the image, signed, and confirm it; the flash's figures for the report."""
    tell(f"{len(image_bytes)} bytes")
    flashed = await_confirmation(client, flash_image(client, sign(image_bytes)))
    if flashed["state"] != "confirmed":
        raise DriveError(f"the drive did not confirm the new image: {flashed['state']}")
    return {k: flashed[k] for k in ("bytes", "crc32", "slot", "trial", "state")}


def _experiments(lab: DriveLab, steps: _Steps, document: dict[str, Any],
                 traces: dict[str, dict[str, Any]]) -> float:
    """The paper's three experiments, each controller and the oracle, into ``document`` and
    ``traces``; returns the simulated seconds."""
    for experiment in EXPERIMENTS:
        tell = steps.step(experiment)
        document[experiment], traces[experiment] = {}, {}
        for controller in (*CONTROLLERS, ORACLE):
            lab.progress = lambda text, c=controller, t=tell: t(f"{c} {text}")
            tell(controller)
            figures, trace = lab.run_controller(experiment, controller)
            document[experiment][result_key(controller)] = figures
            traces[experiment][result_key(controller)] = trace
    lab.close()
    return lab.sim_time_s


OBSERVER_PRESET = "fcpid-observer"


def observer_friction_run(params: ControllerParams, platform: PlatformConfig,
                          options: DemoOptions) -> RunTrace:
    """Exp. 1 with the observer preset on the co-simulation of the demo's platform: the same
    image and tick the drive runs, with the plant's friction recorded (the emulator's truth,
    which no drive sends), for the plot of the estimate beside it."""
    image = build_controller_image(params.with_features(CONTROLLERS[OBSERVER_PRESET]))
    segments, _ = square_segments(image.header.scalings, options.plan.square_periods)
    return CosimSequenceRunner(image, platform, seed=options.seed).run(segments)


Signer = Callable[[bytes], bytes]
"""Signs an image for the demo's drive (which flashes signed images only)."""


def _drive(stack: ExitStack, platform: PlatformConfig, params: ControllerParams,
           options: DemoOptions, bus: can.BusABC | None, keys: str | None
           ) -> tuple[DriveClient, Rig | None, Signer]:
    """The demo's drive client, the emulator's rig and the image signer: the embedded
    emulator's (its factory image built from ``params``, flash in memory, fresh keys of its
    own), or drive ``options.node`` on ``bus`` with the key directory ``keys``."""
    node = options.node
    if bus is None:
        factory = build_controller_image(params)
        emulator = stack.enter_context(EmbeddedEmulator(platform, {node: factory},
                                                        flashes={node: Flash()}))
        return stack.enter_context(emulator.client(node)), Rig(seed=options.seed), emulator.sign
    from host.keys import (
        ACCESS_SECRET,
        SIGNING_KEY,
        keys_directory,
        load_access_secret,
        load_signing_key,
    )
    from protocol.signing import sign_image

    directory = keys_directory(keys, "fcpid demo on a bus")
    signer = load_signing_key(directory / SIGNING_KEY)
    client = stack.enter_context(DriveClient(
        bus, node, access_secret=load_access_secret(directory / ACCESS_SECRET),
        timeout_s=CLIENT_TIMEOUT_S))
    return (client, Rig(seed=options.seed) if detect_rig(client) else None,
            lambda data: sign_image(data, signer))
