"""Write the conformance vectors under tests/vectors/ (images and per-tick CSV files).

    python tools/gen_vectors.py [--out tests/vectors]

Inputs come from fixed sequences (steps, square waves, ramps, zero crossings, saturation, noise,
position ramps, mode changes, a held load, extreme values). Closed-loop sequences close the
loop through a small *integer-only* plant (inertia, Coulomb friction with stiction, LCG gyro
noise, a load torque where a sequence asks for one), so the gyro column looks like real
closed-loop data and regeneration is exactly reproducible. The vectors then record, tick by
tick, what the controller image does with those inputs.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_sim.controller import FcpidController  # noqa: E402
from firmware_sim.vectors import TickInput, format_vector, record_row  # noqa: E402
from host.image_builder import build_controller_image  # noqa: E402
from host.params import REFERENCE_PARAMS, ControllerParams, load_params  # noqa: E402
from protocol.image import (  # noqa: E402
    FEATURE_PRESETS,
    KD_SHARE_ONE_Q15,
    OBSERVER_MAX_STATES,
    ControllerImage,
    FeatureFlag,
    ObserverCoefficients,
)
from protocol.modes import ControlMode  # noqa: E402
from protocol.scaling import INT32_MAX, INT32_MIN, LUT_POINTS_DEFAULT, Scalings  # noqa: E402

DEFAULT_OUT = ROOT / "tests" / "vectors"
SPEED, POSITION, TORQUE, DISABLED = (int(m) for m in (ControlMode.SPEED, ControlMode.POSITION,
                                                      ControlMode.TORQUE, ControlMode.DISABLED))


class Lcg:
    """Deterministic integer noise (Numerical Recipes LCG), identical on every platform."""

    def __init__(self, seed: int) -> None:
        self.state = seed & 0xFFFFFFFF

    def next_signed(self, amplitude: int) -> int:
        """Uniform integer in [-amplitude, amplitude]."""
        self.state = (1664525 * self.state + 1013904223) & 0xFFFFFFFF
        return (self.state * (2 * amplitude + 1) >> 32) - amplitude


@dataclass
class IntegerPlant:
    """w += (cmd - load - friction) * gain per tick; stiction holds w at 0 while the net torque
    |cmd - load| is below breakaway. ``load_q15``: an external torque (an unbalance), 0 unless
    the sequence sets one."""

    gain_q31_per_q15: int
    coulomb_q15: int
    breakaway_q15: int
    noise_q31: int
    seed: int
    w_q31: int = 0
    load_q15: int = 0

    def __post_init__(self) -> None:
        self.rng = Lcg(self.seed)

    def step(self, cmd_q15: int) -> int:
        """Advance one tick under ``cmd_q15``; returns the next gyro reading (Q31)."""
        w = self.w_q31
        drive = cmd_q15 - self.load_q15
        if w == 0 and abs(drive) < self.breakaway_q15:
            w = 0
        else:
            friction = self.coulomb_q15 if (w > 0 or (w == 0 and drive > 0)) else \
                -self.coulomb_q15
            new = w + (drive - friction) * self.gain_q31_per_q15
            w = 0 if (w > 0 > new) or (w < 0 < new) else max(min(new, INT32_MAX), INT32_MIN)
        self.w_q31 = w
        return max(min(w + self.rng.next_signed(self.noise_q31), INT32_MAX), INT32_MIN)


VECTOR_PLANT_INERTIA_KG_M2 = 0.02
"""The closed-loop sequences' integer plant's inertia."""

Reference = Callable[[int], tuple[int, int, int]]
"""tick -> (mode, ref, pos_ref)."""


@dataclass(frozen=True)
class Sequence:
    """A named input sequence: its reference programme, length and whether the loop is closed;
    ``load_nm`` from tick ``load_from`` on: an external torque on the plant."""

    name: str
    ticks: int
    reference: Callable[[Scalings], Reference]
    closed_loop: bool = True
    description: str = ""
    load_nm: float = 0.0
    load_from: int = 0


def _speed(s: Scalings, rad_s: float) -> int:
    return s.speed_to_q31(rad_s)


def _step(s: Scalings) -> Reference:
    amp = _speed(s, math.radians(0.2))
    return lambda n: (SPEED, amp if n >= 50 else 0, 0)


def _square(s: Scalings) -> Reference:
    amp = _speed(s, math.radians(0.2))
    return lambda n: (SPEED, amp if (n // 180) % 2 == 0 else -amp, 0)


def _ramp(s: Scalings) -> Reference:
    lo = _speed(s, -0.02)
    return lambda n: (SPEED, lo + (-2 * lo) * n // 799, 0)


def _reversals(s: Scalings) -> Reference:
    pattern = (0.004, 0.0, -0.003, -0.006, 0.0, 0.002, -0.001, 0.008)
    return lambda n: (SPEED, _speed(s, pattern[(n // 60) % len(pattern)]), 0)


def _saturation(s: Scalings) -> Reference:
    hi = _speed(s, 1.5)
    return lambda n: (SPEED, hi if n < 300 else -hi if n < 600 else 0, 0)


def _noise(s: Scalings) -> Reference:
    return lambda n: (SPEED, 0, 0)


def _position(s: Scalings) -> Reference:
    v = _speed(s, math.radians(0.05))
    return lambda n: (POSITION, v if n < 500 else 0, v * min(n, 500))


def _modes(s: Scalings) -> Reference:
    amp = _speed(s, 0.01)

    def ref(n: int) -> tuple[int, int, int]:
        if n < 100:
            return TORQUE, (n - 50) * 200, 0
        if n < 200:
            return SPEED, amp, 0
        if n < 250:
            return DISABLED, 0, 0
        if n < 400:
            return SPEED, -amp, 0
        if n < 450:
            return TORQUE, 40000 if n < 425 else -40000, 0
        return POSITION, 0, 0

    return ref


def _speeds(s: Scalings) -> Reference:
    """Square waves at several speeds, half-periods shortening: reversals at 0.05 to 2 deg/s,
    the last ones before the pre-sliding range is crossed."""
    plan = ((0.05, 120), (0.2, 90), (1.0, 60), (2.0, 30), (0.2, 12), (0.05, 8))
    edges, at = [], 0
    for deg_s, half in plan:
        for k in range(4):
            edges.append((at, _speed(s, math.radians(deg_s)) * (1 if k % 2 == 0 else -1)))
            at += half

    def ref(n: int) -> tuple[int, int, int]:
        value = 0
        for start, v in edges:
            if n >= start:
                value = v
        return SPEED, value, 0

    return ref


def _base(s: Scalings) -> Reference:
    """Position hold while the base moves: a triangle wave of the base rate (integer, ±0.6 rad/s,
    0.25 s per ramp) reaches the tick as its base_rate_q31 input (BASE_RELATIVE)."""
    return lambda n: (POSITION, 0, 0)


def base_rate_input(s: Scalings, seq_name: str, n: int) -> int:
    """The base_rate_q31 input of tick ``n`` (0 but for the base sequence)."""
    if seq_name != "base":
        return 0
    peak, quarter = _speed(s, 0.6), 250
    phase = n % (4 * quarter)
    if phase < quarter:
        return peak * phase // quarter
    if phase < 3 * quarter:
        return peak - 2 * peak * (phase - quarter) // (2 * quarter)
    return -peak + peak * (phase - 3 * quarter) // quarter


def _load(s: Scalings) -> Reference:
    """Standstill, a held load torque from tick 100 (the sequence's load_nm), then a step the
    torque limit cuts while the observer holds the load's estimate, then standstill again."""
    hi = _speed(s, 1.5)
    return lambda n: (SPEED, hi if 500 <= n < 700 else 0, 0)


def _switch(s: Scalings) -> Reference:
    """Speed and position mode in turn without leaving closed loop (the loop state and the
    observer carry over), then a reset (disabled) and closed loop again from rest: speed
    0.05 deg/s, position following the same ramp, a position hold, speed backwards, disabled,
    speed again."""
    v = _speed(s, math.radians(0.05))

    def ref(n: int) -> tuple[int, int, int]:
        if n < 200:
            return SPEED, v, 0
        if n < 400:
            return POSITION, v, v * n
        if n < 550:
            return POSITION, 0, v * 400
        if n < 700:
            return SPEED, -v, 0
        if n < 750:
            return DISABLED, 0, 0
        return SPEED, v, 0

    return ref


def _extremes(s: Scalings) -> Reference:
    rng = Lcg(7)
    values = (INT32_MAX, INT32_MIN, 0, 1, -1, INT32_MAX // 2, INT32_MIN // 2)

    def ref(n: int) -> tuple[int, int, int]:
        mode = (SPEED, POSITION, SPEED, SPEED)[n % 4]
        r = values[(n // 3) % len(values)] if n % 5 else rng.next_signed(INT32_MAX)
        pos = rng.next_signed(1 << 62)
        return mode, r, pos

    return ref


SEQUENCES = (
    Sequence("step", 600, _step, description="speed step 0 -> 0.2 deg/s at tick 50"),
    Sequence("square", 1100, _square, description="+-0.2 deg/s square wave, 360 ms period"),
    Sequence("ramp", 800, _ramp, description="speed ramp -0.02 -> +0.02 rad/s (zero crossing)"),
    Sequence("reversals", 960, _reversals, description="small references, zeros, reversals"),
    Sequence("saturation", 900, _saturation, description="+-1.5 rad/s steps: torque limit, "
             "alpha_i = 0, anti-windup"),
    Sequence("noise", 600, _noise, description="zero reference, noisy gyro"),
    Sequence("position", 900, _position, description="position ramp 0.05 deg/s, then hold"),
    Sequence("modes", 600, _modes, description="torque, speed, disabled, position mode changes"),
    Sequence("extremes", 400, _extremes, closed_loop=False,
             description="int32 extremes and random values in every input (open loop)"),
    Sequence("speeds", 1300, _speeds, description="square waves at 0.05-2 deg/s with shorter "
             "and shorter half-periods: reversals from every state of the pre-sliding range"),
    Sequence("base", 1200, _base, description="position hold under a triangle-wave base rate "
             "(base_rate_q31 input)"),
    Sequence("load", 900, _load, description="standstill under a held 0.3 N.m load from tick "
             "100, a +1.5 rad/s step into the torque limit at 500, standstill again at 700",
             load_nm=0.3, load_from=100),
    Sequence("switch", 1000, _switch, description="speed, position and speed mode without "
             "leaving closed loop, then disabled (a reset) and speed mode again from rest"),
)


OBSERVER_SEQUENCES = ("step", "square", "reversals", "saturation", "modes", "base", "load",
                      "switch", "extremes")
"""What the observer images run: start from rest, square wave, reversals, the torque limit
(with a large estimate under load too), mode changes and resets, the base rate, extremes."""


def vector_params(base: ControllerParams
                  ) -> dict[str, tuple[ControllerParams, int, tuple[str, ...]]]:
    """The fixed images' designs: (params, LUT points, the sequences each one runs)."""
    every = tuple(seq.name for seq in SEQUENCES
                  if seq.name not in ("speeds", "base", "load", "switch"))
    # the fcpid-observer preset as built from the params file, its [observer] the defaults (the
    # reference axis) but for half of kd (what the rule gives the reference): on the
    # vector plant, nearly twice as heavy and without a gyro lag, it limit-cycles against its
    # bound, which pins the estimate's clamp and the states' saturation
    observer = replace(base, observer=replace(base.observer, derivative_scale=0.5)
                       ).with_features(FEATURE_PRESETS["fcpid-observer"])
    # designed for the vector plant (its inertia, a slower friction model) with the exact
    # discretisation, the current loop's lag and one sample of gyro delay: six states (the most
    # the section holds), a non-zero gamma_prev (the previous command held for the actuation
    # delay), an estimate that tracks a load inside its bound, and no derivative
    observer_zoh = replace(observer, observer=replace(
        observer.observer, model="zoh", gyro_delay_samples=1,
        inertia_kg_m2=VECTOR_PLANT_INERTIA_KG_M2, process_noise=1e2, derivative_scale=0.0))
    tight = replace(base, torque_fs_nm=1.0, torque_limit_nm=0.4, t_f=0.0, lambda1=0.0,
                    kp=8.0, ki=300.0, kd=0.004, tau_g=1e-3, loop_bandwidth_hz=80.0,
                    t_yh_min_s=0.001)
    default = LUT_POINTS_DEFAULT
    return {
        "fcpid": (base.with_features(FeatureFlag.fcpid()), default, every),
        "pid": (base.with_features(FeatureFlag.pid_baseline()), default, every),
        "tight": (tight.with_features(FeatureFlag.fcpid()), 33,
                  ("square", "reversals", "saturation", "extremes")),
        "presliding": (base.with_features(FeatureFlag.fcpid_presliding()), default,
                       ("step", "square", "reversals", "saturation", "speeds", "base",
                        "extremes")),
        "presliding_tight": (replace(tight, presliding_stiffness_cw=15000.0,
                                     presliding_stiffness_ccw=6000.0, dahl_exponent=0.5
                                     ).with_features(FeatureFlag.fcpid_presliding()), 33,
                             ("speeds", "saturation", "extremes")),
        "observer": (observer, default, OBSERVER_SEQUENCES),
        "observer_zoh": (observer_zoh, 33, ("square", "reversals", "saturation", "load",
                                             "switch", "extremes")),
    }


def extreme_observer_image(base: ControllerImage) -> ControllerImage:
    """An observer at the ends of its domain, which no params file gives: six states, every
    coefficient of its model and gain INT32_MIN or INT32_MAX (alternating: products of both
    signs at 2**62), the whole of the PID's derivative, a bound of 1.0, on a torque limit of 1.0
    and a look-up feed-forward of ±1.0 (eq 7 at full scale, no static zone), so a command at
    one limit meets a feed-forward at the other and the model input cmd - ff reaches
    65535 << 16, beyond int32."""
    m = OBSERVER_MAX_STATES
    c = base.coefficients
    n = c.lut_points

    def extreme(k: int) -> int:
        return INT32_MIN if k % 2 else INT32_MAX

    full = replace(c.cw, f_max_q15=32767, f_k_q15=32767)
    coefficients = replace(c, flags=int(FeatureFlag.FEEDFORWARD | FeatureFlag.OBSERVER),
                           torque_limit_q31=INT32_MAX, speed_limit_q31=INT32_MAX, cw=full,
                           ccw=full)
    observer = ObserverCoefficients(
        states=m, measured=m - 1, disturbance=0, start_mask=(1 << m) - 1, bound_q31=INT32_MAX,
        kd_share_q15=KD_SHARE_ONE_Q15,
        phi_q23=tuple(extreme(i + j) for i in range(m) for j in range(m)),
        gamma_prev_q23=tuple(extreme(i) for i in range(m)),
        gamma_new_q23=tuple(extreme(i + 1) for i in range(m)),
        gain_q23=tuple(extreme(i) for i in range(m)),
        rest_gain_q23=tuple(extreme(i + 2) for i in range(m)))
    return replace(base, coefficients=coefficients, stribeck_cw=(32767,) * n,
                   stribeck_ccw=(32767,) * n, observer=observer, _encoded=b"")


def vector_images(base: ControllerParams) -> dict[str, tuple[ControllerImage, tuple[str, ...]]]:
    """The fixed images and which sequences each one runs."""
    images = {name: (build_controller_image(params, lut_points=points), sequences)
              for name, (params, points, sequences) in vector_params(base).items()}
    images["observer_extreme"] = (extreme_observer_image(images["observer_zoh"][0]),
                                  ("extremes",))
    return images


def generate(image: ControllerImage, seq: Sequence, seed: int) -> Iterator[tuple[int, ...]]:
    """Run ``seq`` against ``image`` (closing the loop through the integer plant if asked)."""
    s = image.header.scalings
    reference = seq.reference(s)
    plant = IntegerPlant(
        gain_q31_per_q15=round(s.torque_fs_nm / (1 << 15) / VECTOR_PLANT_INERTIA_KG_M2
                               * s.period_s / s.speed_fs_rad_s * (1 << 31)),
        coulomb_q15=s.torque_to_q15(0.12), breakaway_q15=s.torque_to_q15(0.25),
        noise_q31=s.speed_to_q31(3e-4), seed=seed)
    load_q15 = s.torque_to_q15(seq.load_nm)
    ctl = FcpidController(image)
    rng = Lcg(seed)
    gyro = 0
    for n in range(seq.ticks):
        mode, ref, pos_ref = reference(n)
        base_rate = base_rate_input(s, seq.name, n)
        if not seq.closed_loop:
            gyro = rng.next_signed(INT32_MAX) if n % 3 else (INT32_MAX, INT32_MIN)[n % 2]
            base_rate = rng.next_signed(INT32_MAX) if n % 7 else (INT32_MIN, INT32_MAX)[n % 2]
        inp = TickInput(gyro, mode, ref, pos_ref, base_rate)
        cmd = ctl.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref, inp.base_rate_q31)
        yield record_row(n, inp, ctl)
        if seq.closed_loop:
            plant.load_q15 = load_q15 if n + 1 >= seq.load_from else 0
            gyro = plant.step(cmd)


def write_vectors(out: Path, params_path: Path = REFERENCE_PARAMS) -> list[Path]:
    """Write every image and vector file into ``out``; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    base = load_params(params_path)
    for seed, (name, (image, names)) in enumerate(vector_images(base).items(), start=1):
        image_path = out / f"{name}.fcpimg"
        image_path.write_bytes(image.to_bytes())
        written.append(image_path)
        for seq in SEQUENCES:
            if seq.name not in names:
                continue
            text = format_vector(image_path.name, image.crc32,
                                 f"sequence: {seq.name} ({seq.description})",
                                 generate(image, seq, seed))
            path = out / f"{name}__{seq.name}.csv"
            path.write_text(text, encoding="utf-8")
            written.append(path)
    return written


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    args = parser.parse_args()
    files = write_vectors(args.out)
    total = sum(p.stat().st_size for p in files)
    print(f"wrote {len(files)} files ({total / 1e6:.2f} MB) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
