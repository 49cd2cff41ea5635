"""Benchmarks gathered by ``fcpid bench`` (wall-clock speed of this Python image; not tests)."""

from __future__ import annotations

import math
import platform
import random
import time
from collections.abc import Callable
from typing import Any

from firmware_sim.engines import new_controller
from firmware_sim.netsim import Network
from firmware_sim.platform.config import reference_platform
from host.image_builder import build_controller_image
from host.params import ControllerParams
from protocol import frames as fr
from protocol.frames import Controlword, DriveState
from protocol.image import ControllerImage, FeatureFlag
from protocol.modes import ControlMode
from workbench.simulate import spawned_sim

SQUARE_AMPLITUDE_RAD_S = math.radians(0.2)
SQUARE_HALF_PERIOD_TICKS = 180


def square_wave_inputs(params: ControllerParams, ticks: int,
                       seed: int = 1) -> list[tuple[int, int]]:
    """(gyro_q31, ref_q31) pairs: the paper's ±0.2 °/s, 360 ms square wave with a noisy gyro."""
    image = build_controller_image(params)
    s = image.header.scalings
    amp = s.speed_to_q31(SQUARE_AMPLITUDE_RAD_S)
    rng = random.Random(seed)
    out = []
    for n in range(ticks):
        ref = amp if (n // SQUARE_HALF_PERIOD_TICKS) % 2 == 0 else -amp
        gyro = s.speed_to_q31(s.speed_from_q31(ref) * 0.9 + rng.gauss(0.0, 5e-4))
        out.append((gyro, ref))
    return out


def controller_ticks_per_second(params: ControllerParams, features: FeatureFlag,
                                ticks: int = 200_000, repeats: int = 3,
                                engine: str = "python") -> float:
    """Best-of-``repeats`` rate of the controller tick alone (inputs precomputed), one call
    from Python per tick, on ``engine`` (:mod:`firmware_sim.engines`)."""
    image = build_controller_image(params.with_features(features))
    inputs = square_wave_inputs(params, ticks)
    mode = int(ControlMode.SPEED)
    best = math.inf
    for _ in range(repeats):
        ctl = new_controller(image, engine)
        tick = ctl.tick
        start = time.perf_counter()
        for gyro, ref in inputs:
            tick(gyro, mode, ref)
        best = min(best, time.perf_counter() - start)
    return ticks / best


def c_replay_ticks_per_second(params: ControllerParams, ticks: int = 200_000,
                              repeats: int = 3) -> float:
    """Best-of-``repeats`` rate of the C tick replaying a file: many ticks per call, the
    controller's telemetry and state kept after every tick (as ``fcpid image replay --engine
    c`` runs; the CSV text around it is not counted)."""
    import numpy as np

    from firmware.host import HostController, input_dtype, run_ticks

    image = build_controller_image(params.with_features(FeatureFlag.fcpid()))
    pairs = np.array(square_wave_inputs(params, ticks), dtype=np.int64)
    inputs = np.zeros(ticks, dtype=input_dtype())
    inputs["gyro_q31"], inputs["ref"] = pairs[:, 0], pairs[:, 1]
    inputs["mode"] = int(ControlMode.SPEED)
    best = math.inf
    for _ in range(repeats):
        ctl = HostController(image)
        start = time.perf_counter()
        for _after in run_ticks(ctl, inputs):
            pass
        best = min(best, time.perf_counter() - start)
    return ticks / best


C_ENGINE_IMAGES = (("fcpid", FeatureFlag.fcpid()), ("pid", FeatureFlag.pid_baseline()),
                   ("presliding", FeatureFlag.fcpid_presliding()))
"""The images the C engine figures are measured on: the paper's FCPID, the eq 13 PID and the
FCPID with the pre-sliding feed-forward in place of the static zone."""


def cortex_m4_tick_costs(params: ControllerParams, ticks: int) -> dict[str, Any]:
    """Instructions per tick (max, mean) of the :data:`C_ENGINE_IMAGES` on the emulated
    Cortex-M4 over the square wave, and the program's flash and RAM."""
    from firmware.cortex_m4 import CortexM4Controller

    out: dict[str, Any] = {"ticks": ticks}
    mode = int(ControlMode.SPEED)
    memory = []
    for name, features in C_ENGINE_IMAGES:
        ctl = CortexM4Controller(build_controller_image(params.with_features(features)),
                                 count_instructions=True)
        for gyro, ref in square_wave_inputs(params, ticks):
            ctl.tick(gyro, mode, ref)
        out[name] = {"max": ctl.costs.max, "mean": ctl.costs.mean}
        memory.append(ctl.cpu.memory())
    deepest = max(memory, key=lambda m: m.ram_bytes)
    out.update(text_bytes=deepest.text_bytes, ram_bytes=deepest.ram_bytes,
               stack_bytes=deepest.stack_bytes)
    return out


def cosim_realtime_factor(params: ControllerParams, ticks: int,
                          engine: str = "python") -> dict[str, Any]:
    """Plant plus FCPID tick in-process at 1 kHz on the paper's square wave, run by the
    drive's sequencer as the experiments run it (not recording), on ``engine``: × real
    time."""
    from firmware_sim.cosim import CoSimulation
    from firmware_sim.drive.sequencer import Sequencer, Step

    image = build_controller_image(params.with_features(FeatureFlag.fcpid()))
    platform = reference_platform().with_base("none")
    s = image.header.scalings
    amp = s.speed_to_q31(SQUARE_AMPLITUDE_RAD_S)
    half = SQUARE_HALF_PERIOD_TICKS
    square = tuple(Step(int(ControlMode.SPEED), half, sign * amp, sign * amp)
                   for _ in range(ticks // (2 * half) + 1) for sign in (1, -1))
    best = math.inf
    for _ in range(2):
        sim = CoSimulation(image, platform, engine=engine)
        seq = Sequencer()
        seq.start(square, 0, 0)
        start = time.perf_counter()
        sim.run_sequence(seq, 0, ticks, record=False)
        best = min(best, time.perf_counter() - start)
    return {"ticks": ticks, "sub_steps": platform.axis.sub_steps,
            "realtime_factor": ticks * s.period_s / best}


def _enabled_network(image: ControllerImage) -> Network:
    """The reference axis (still base) and an FCPID drive walked to operation enabled in
    speed mode by setpoint frames, as a host would."""
    net = Network(reference_platform().with_base("none"), {1: image})
    setpoint_id = fr.can_id(fr.Function.SETPOINT, 1)
    for cw, _ in fr.ENABLE_SEQUENCE:
        net.inject(setpoint_id, fr.SETPOINT.encode(int(cw), int(ControlMode.SPEED), 0, 0))
        net.run(5)
    if net.drives[1].state != DriveState.OPERATION_ENABLED:
        raise RuntimeError(f"bench: the drive did not enable ({net.drives[1].state.name})")
    return net


def drive_square_wave(net: Network, ticks: int) -> None:
    """Run ``ticks`` periods of the paper's ±0.2 °/s, 360 ms square wave on drive 1, its
    setpoint frames injected at each half period as a host sends them."""
    setpoint_id = fr.can_id(fr.Function.SETPOINT, 1)
    amplitude = round(SQUARE_AMPLITUDE_RAD_S / fr.SPEED_LSB_RAD_S)
    square = [fr.SETPOINT.encode(int(Controlword.ENABLE_OPERATION), int(ControlMode.SPEED), 0,
                                 sign * amplitude) for sign in (1, -1)]
    for n in range(ticks):
        if n % SQUARE_HALF_PERIOD_TICKS == 0:
            net.inject(setpoint_id, square[(n // SQUARE_HALF_PERIOD_TICKS) % 2])
        net.step()


def network_realtime_factor(params: ControllerParams, ticks: int) -> dict[str, Any]:
    """Drive node + platform node on the simulated bus, every cyclic frame encoded, arbitrated
    (worst-case stuffing, the simulator's default) and decoded, × real time: with the drive
    running FCPID in closed loop on the paper's square wave (its setpoint frames injected as
    a host sends them), the figure the target applies to; and with the drive idle (disabled,
    the control law skipped)."""
    image = build_controller_image(params.with_features(FeatureFlag.fcpid()))
    best = best_idle = math.inf
    frames = 0
    for _ in range(5):  # best of 5: the figure is the code's speed, not the machine's noise
        net = _enabled_network(image)
        start = time.perf_counter()
        drive_square_wave(net, ticks)
        best = min(best, time.perf_counter() - start)
        frames = net.bus.stats.frames
        idle = Network(reference_platform().with_base("none"), {1: image})
        start = time.perf_counter()
        idle.run(ticks)
        best_idle = min(best_idle, time.perf_counter() - start)
    period_s = image.header.scalings.period_s
    return {"ticks": ticks, "frames": frames, "bus_load": frames and net.bus.load,
            "realtime_factor": ticks * period_s / best,
            "idle_realtime_factor": ticks * period_s / best_idle}


def socketcand_telemetry(params: ControllerParams, seconds: float) -> dict[str, Any]:
    """``fcpid sim --realtime`` serving socketcand in its own process; this process records
    telemetry over loopback with fcpid's socketcand client (:mod:`host.socketcand`): lost
    ticks, and the simulator's missed deadlines (from its JSON report)."""
    import json
    import tempfile
    from pathlib import Path

    from host.socketcand import SocketcandBus
    from host.telemetry import record

    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "sim.json"
        with spawned_sim("--realtime", "--json", str(stats_path)) as (port, _proc):
            bus = SocketcandBus("can0", "127.0.0.1", port)
            ticks = round(seconds * 1000)
            try:
                result = record(bus, 1, ticks, Path(tmp) / "bench.log",
                                wall_timeout_s=seconds * 2 + 10)
            finally:
                bus.shutdown()
        sim = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    return {"seconds": seconds, "ticks_requested": ticks, "ticks_recorded": result["ticks"],
            "lost_ticks": result["lost_ticks"], "frames": sum(result["frames"].values()),
            "sim_ticks": sim.get("ticks"), "missed_deadlines": sim.get("missed_deadlines")}


def flash_throughput(params: ControllerParams, over_socketcand: bool) -> dict[str, Any]:
    """fcpid flash's transfer rate for a signed image with 1025-point LUTs (7 KiB), in process
    on the virtual bus, or to ``fcpid sim --flash --provision`` in another process over
    socketcand (fresh keys for the run)."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from host.keys import KeyMaterial, write_keys
    from host.socketcand import SocketcandBus
    from protocol.signing import sign_image

    keys = KeyMaterial.generate()
    big = build_controller_image(replace(params, kp=params.kp * 1.01), lut_points=1025)
    data = sign_image(big.to_bytes(), keys.signing_key)
    with tempfile.TemporaryDirectory() as tmp:
        flash_path = Path(tmp) / "bench.flash"
        if not over_socketcand:
            result = _flash_in_process(params, keys, flash_path, data)
        else:
            write_keys(Path(tmp) / "keys", keys)
            with spawned_sim("--flash", str(flash_path), "--provision",
                             str(Path(tmp) / "keys")) as (port, _proc):
                result = _flash_over(SocketcandBus("can0", "127.0.0.1", port), keys, data)
    return {"image_bytes": len(data), "bytes_per_s": result["bytes_per_s"],
            "seconds": result["seconds"], "slot": result["slot"]}


def _flash_over(bus: Any, keys: Any, data: bytes) -> dict[str, Any]:
    """fcpid flash of ``data`` to drive 1 on ``bus`` (shut down after)."""
    from host.client import DriveClient
    from host.flash import flash_image

    try:
        with DriveClient(bus, 1, access_secret=keys.access_secret, timeout_s=5.0) as client:
            return flash_image(client, data)
    finally:
        bus.shutdown()


def _flash_in_process(params: ControllerParams, keys: Any, flash_path: Any, data: bytes
                      ) -> dict[str, Any]:
    """:func:`_flash_over` a virtual bus to a simulated network in this process (its drive
    provisioned with ``keys``, its flash at ``flash_path``)."""
    import threading

    import can

    from firmware_sim.flash import Flash, Provisioning
    from firmware_sim.netsim import Network
    from firmware_sim.runner import SimRunner
    from firmware_sim.transport import PythonCanPort

    platform = reference_platform().with_base("none")
    net = Network(platform, {1: build_controller_image(params)},
                  flashes={1: Flash(flash_path)},
                  provisioning={1: Provisioning(keys.public_key, keys.access_secret)})
    channel = "fcpid-bench-flash"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    runner = SimRunner(net, [PythonCanPort(sim_bus)])
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        return _flash_over(can.Bus(interface="virtual", channel=channel), keys, data)
    finally:
        runner.request_stop()
        thread.join(5)
        sim_bus.shutdown()


def demo_wall_time(seed: int = 1, engine: str = "python") -> dict[str, Any]:
    """The full ``fcpid demo`` on the reference platform (into a temporary directory), its
    drive and platform on ``engine``."""
    import tempfile
    from pathlib import Path

    from firmware_sim.engines import engine_selected
    from host.params import REFERENCE_PARAMS, load_params
    from workbench.demo import DemoOptions, run_demo

    with tempfile.TemporaryDirectory() as tmp, engine_selected(engine):
        document = run_demo(reference_platform(), load_params(REFERENCE_PARAMS),
                            DemoOptions(seed=seed), Path(tmp))
    return {"elapsed_s": document["elapsed_s"], "sim_time_s": document["sim_time_s"],
            "realtime_factor": document["sim_time_s"] / document["elapsed_s"]}


def c_engine_figures(params: ControllerParams, ticks: int,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The C port's figures: tick rates from Python (per call, and replaying many ticks per
    call), the co-simulation on each engine (C tick and C plant on ``c``), the network on the
    c engine, and the Cortex-M4's cost per tick. Without the ``c``/``cortex-m4`` extras, the
    reason instead."""
    from firmware.build import BuildError
    from firmware_sim.engines import EngineUnavailableError, engine_selected

    out: dict[str, Any] = {}
    try:
        if progress:
            progress("C tick (per call, replay)")
        out["ticks_per_s_per_call"] = {
            name: controller_ticks_per_second(params, features, ticks, engine="c")
            for name, features in C_ENGINE_IMAGES}
        out["ticks_per_s_replay"] = c_replay_ticks_per_second(params, ticks)
        out["cosim"] = {}
        for engine, n in (("c", max(ticks // 4, 1000)), ("cortex-m4", max(ticks // 40, 500))):
            if progress:
                progress(f"co-simulation, {engine} engine")
            out["cosim"][engine] = cosim_realtime_factor(params, n, engine=engine)
        if progress:
            progress("network, c engine")
        with engine_selected("c"):
            out["network"] = network_realtime_factor(params, max(ticks // 20, 1000))
        if progress:
            progress("Cortex-M4 instructions per tick")
        out["cortex_m4"] = cortex_m4_tick_costs(params, max(ticks // 40, 500))
    except (BuildError, EngineUnavailableError, ImportError) as exc:
        out["unavailable"] = str(exc)
    return out


def run_benchmarks(params: ControllerParams, ticks: int,
                   progress: Callable[[str], None] | None = None,
                   socketcand_seconds: float = 5.0, demo: bool = True) -> dict[str, Any]:
    """Every benchmark figure of the project, as one JSON-ready document: the tick, the
    co-simulation, the network and the demo on the python engine, and beside them on the c
    engine (:func:`c_engine_figures`); the socketcand and flash figures on the process's
    default engine."""
    from firmware_sim.engines import engine_selected

    results: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "ticks": ticks,
        "controller_ticks_per_s": {},
    }
    for name, features in (("fcpid", FeatureFlag.fcpid()), ("pid", FeatureFlag.pid_baseline())):
        if progress:
            progress(f"controller tick ({name})")
        results["controller_ticks_per_s"][name] = controller_ticks_per_second(
            params, features, ticks)
    if progress:
        progress("co-simulation")
    results["cosim"] = cosim_realtime_factor(params, max(ticks // 4, 1000))
    results["c_engine"] = c_engine_figures(params, ticks, progress)
    if progress:
        progress("network (drive + platform nodes, all frames)")
    with engine_selected("python"):  # the c engine's figure is c_engine_figures'
        results["network"] = network_realtime_factor(params, max(ticks // 20, 1000))
    if socketcand_seconds:
        if progress:
            progress(f"socketcand telemetry, {socketcand_seconds:g} s real time")
        results["socketcand"] = socketcand_telemetry(params, socketcand_seconds)
    if progress:
        progress("flash throughput")
    results["flash"] = {"in_process": flash_throughput(params, over_socketcand=False),
                        "socketcand": flash_throughput(params, over_socketcand=True)}
    if demo:
        if progress:
            progress("fcpid demo (full, reference platform)")
        results["demo"] = demo_wall_time()
        if "unavailable" not in results["c_engine"]:
            if progress:
                progress("fcpid demo, c engine")
            results["c_engine"]["demo"] = demo_wall_time(engine="c")
    return results


def benchmark_rows(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(figure, measured value, target) for every figure of a :func:`run_benchmarks`
    document, in the order ``fcpid bench`` prints them and docs/benchmarks.md lists them."""
    rows: list[tuple[str, str, str]] = []
    for name, rate in results["controller_ticks_per_s"].items():
        rows.append((f"controller tick ({name}), ticks/s", f"{rate:,.0f}",
                     "≥ 100,000" if name == "fcpid" else ""))
    c = results.get("c_engine", {})
    python_rate = results["controller_ticks_per_s"]["fcpid"]
    for name, rate in c.get("ticks_per_s_per_call", {}).items():
        rows.append((f"C tick ({name}), one call from Python per tick, ticks/s",
                     f"{rate:,.0f}", ""))
    if "ticks_per_s_replay" in c:
        rate = c["ticks_per_s_replay"]
        rows.append(("C tick (fcpid) replaying a file, many ticks per call, ticks/s "
                     f"(× Python: {rate / python_rate:.0f})", f"{rate:,.0f}", "≥ 20 × Python"))
    co = results["cosim"]
    rows.append((f"plant + controller at 1 kHz ({co['sub_steps']} sub-steps), × real time",
                 f"{co['realtime_factor']:.1f}", "≥ 40"))
    for engine, figure in c.get("cosim", {}).items():
        ratio = figure["realtime_factor"] / co["realtime_factor"]
        rows.append((f"  the same on the {engine} engine, × real time (× python: {ratio:.1f})",
                     f"{figure['realtime_factor']:.1f}", "≥ 10 × python" if engine == "c"
                     else ""))
    if "cortex_m4" in c:
        m4 = c["cortex_m4"]
        images = [k for k, v in m4.items() if isinstance(v, dict)]
        rows.append(("Cortex-M4 tick (square wave), instructions max / mean: "
                     + "; ".join(images),
                     "; ".join(f"{m4[k]['max']} / {m4[k]['mean']:.0f}" for k in images),
                     "≤ 3,000"))
        rows.append(("Cortex-M4 program: .text / RAM (data + bss + stack), bytes",
                     f"{m4['text_bytes']:,} / {m4['ram_bytes']:,}", ""))
    if "unavailable" in c:
        rows.append(("C engine", "not installed", c["unavailable"]))
    net = results["network"]
    rows.append(("drive + platform nodes, all frames on the simulated bus, FCPID in closed "
                 "loop, × real time", f"{net['realtime_factor']:.1f}", "≥ 25"))
    rows.append(("  the same with the drive idle (control law skipped), × real time",
                 f"{net['idle_realtime_factor']:.1f}", ""))
    if "network" in c:
        ratio = c["network"]["realtime_factor"] / net["realtime_factor"]
        rows.append((f"  the same in closed loop on the c engine, × real time (× python: "
                     f"{ratio:.1f})", f"{c['network']['realtime_factor']:.1f}", ""))
    for where, fl in results.get("flash", {}).items():
        rows.append((f"flash {fl['image_bytes']} bytes ({where.replace('_', ' ')}), KB/s",
                     f"{fl['bytes_per_s'] / 1e3:.1f}", "≥ 20" if where == "in_process" else ""))
    if "socketcand" in results:
        sc = results["socketcand"]
        rows.append((f"socketcand telemetry, {sc['seconds']:g} s real time: lost ticks / "
                     "missed deadlines", f"{sc['lost_ticks']} / {sc['missed_deadlines']}", "0"))
    if "demo" in results:
        d = results["demo"]
        rows.append((f"fcpid demo wall time ({d['sim_time_s']:.0f} s simulated), s",
                     f"{d['elapsed_s']:.1f}", "≤ 120"))
        if "demo" in c:
            rows.append(("  the same on the c engine, s (× python: "
                         f"{d['elapsed_s'] / c['demo']['elapsed_s']:.2f})",
                         f"{c['demo']['elapsed_s']:.1f}", ""))
    return rows


def benchmarks_markdown(results: dict[str, Any]) -> str:
    """The figures of a :func:`run_benchmarks` document as docs/benchmarks.md's table."""
    lines = [f"Python {results['python']} on {results['machine']}, {results['ticks']:,} ticks "
             "per tick-rate figure.", "", "| figure | measured | target |", "|---|---|---|"]
    lines += [f"| {figure.strip()} | {value} | {target} |"
              for figure, value, target in benchmark_rows(results)]
    return "\n".join(lines)
