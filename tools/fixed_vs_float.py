"""Compare the fixed-point image with the float design model.

    python tools/fixed_vs_float.py [--random-ticks 1000000] [--json FILE]

1. Feed-forward: random (direction, estimated speed, static-zone time, t_yh) states, the fixed
   path (``FcpidController.feedforward_q15``) against the float model (eqs 2-12). Tolerance:
   2 Q15 LSB + 0.1 % of f_max of that direction.
2. Whole controller: every closed-loop conformance sequence (tests/vectors) replayed through the
   fixed tick and the float reference with identical inputs (the pre-sliding images too); the
   command difference is checked against the derived bound (docs/controller.md, "Fixed vs
   float") on ticks where both took the same discrete decisions; ticks where a threshold
   decision differs are counted and reported.
3. The friction observer, in a closed loop: the observer preset (the reference params with
   the gains ``fcpid tune`` recorded, docs/results/tune_reference.json) and the float design
   model each close their own loop around the same linear axis (the observer's forward
   model, a friction of constant and viscous parts, the same gyro noise), on Exp. 1's square
   wave. Open-loop replay does not apply: the observer estimates what its own command does
   not explain, so with the gyro held to recorded values a rounding difference integrates
   without bound; in the loop the axis answers and the difference stays bounded. The derived
   bound (:func:`observer_bound_nm`) is the closed loop's gain from an error at the command
   (:func:`host.observer_loop.command_error_gains`) times the controller's own bound, plus
   each observer state's gain times what its coefficient quantisation and rounding add per
   tick.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from firmware_sim.controller import FcpidController  # noqa: E402
from firmware_sim.vectors import TickInput, read_vector  # noqa: E402
from host.design import FloatFcpid  # noqa: E402
from host.image_builder import build_controller_image, quantized_header  # noqa: E402
from host.observer_design import with_observer_tuning  # noqa: E402
from host.observer_loop import command_error_gains  # noqa: E402
from host.observer_model import kalman_gains, observer_model  # noqa: E402
from host.params import REFERENCE_PARAMS, ControllerParams, load_params  # noqa: E402
from protocol.image import (  # noqa: E402
    OBSERVER_MAX_STATES,
    ControllerImage,
    FeatureFlag,
    parse_image,
)
from protocol.modes import ControlMode  # noqa: E402
from protocol.scaling import GAIN_FRAC_BITS, TICK_FRAC_BITS  # noqa: E402
from tools.gen_vectors import vector_params  # noqa: E402

VECTORS = ROOT / "tests" / "vectors"
FLOAT_COMPARABLE = ("step", "square", "ramp", "reversals", "saturation", "noise", "position",
                    "modes", "speeds", "base")
"""Sequences whose inputs stay in range; 'extremes' saturates int32 inputs on purpose, which the
float model (unbounded) does not imitate."""


@dataclass(frozen=True)
class FeedforwardResult:
    samples: int
    worst_excess_nm: float
    worst_error_nm: float
    worst_error_lsb: float
    worst_case: dict

    @property
    def within_tolerance(self) -> bool:
        return bool(self.worst_excess_nm <= 0.0)


def feedforward_tolerance_nm(image: ControllerImage, sign: int) -> float:
    """2 Q15 LSB + 0.1 % of f_max of the commanded direction (N·m)."""
    s = image.header.scalings
    f = image.design.cw if sign > 0 else image.design.ccw
    return 2 * s.torque_fs_nm / (1 << 15) + 1e-3 * f.f_max


def compare_feedforward(image: ControllerImage, params: ControllerParams, samples: int,
                        seed: int = 0) -> FeedforwardResult:
    """Random feed-forward states through both paths; worst error against the tolerance."""
    rng = random.Random(seed)
    fixed = FcpidController(image)
    ref = FloatFcpid(params, period_s=image.header.scalings.period_s)
    s = image.header.scalings
    lsb = s.torque_fs_nm / (1 << 15)
    c = image.coefficients
    worst_excess, worst_err, worst_case = -math.inf, 0.0, {}
    for _ in range(samples):
        sign = rng.choice((1, -1))
        ws = (image.design.cw if sign > 0 else image.design.ccw).omega_s
        kind = rng.random()
        if kind < 0.6:  # Stribeck region, where the LUT works
            w = rng.uniform(-0.5 * ws, 6 * ws)
        else:  # log-spread up to full scale, both signs of the estimate
            w = math.copysign(10 ** rng.uniform(-7, math.log10(s.speed_fs_rad_s * 0.999)),
                              rng.random() - 0.2)
        w_q31 = s.speed_to_q31(w)
        static = rng.random() < 0.4
        if static:
            t_yh_q16 = rng.randint(c.t_yh_min_q16, c.t_yh_max_q16)
            ticks = rng.randint(0, t_yh_q16 >> TICK_FRAC_BITS)
        else:
            t_yh_q16, ticks = 0, None
        q = fixed.feedforward_q15(sign, w_q31, ticks, t_yh_q16)
        t_yh_s = t_yh_q16 / (1 << TICK_FRAC_BITS) * s.period_s
        u = ref.feedforward(sign, s.speed_from_q31(w_q31),
                            None if ticks is None else ticks * s.period_s, t_yh_s)
        err = abs(s.torque_from_q15(q) - u)
        excess = err - feedforward_tolerance_nm(image, sign)
        if excess > worst_excess:
            worst_excess = excess
            worst_case = {"sign": sign, "speed_rad_s": s.speed_from_q31(w_q31),
                          "static_ticks": ticks, "t_yh_s": t_yh_s, "fixed_nm":
                          s.torque_from_q15(q), "float_nm": u}
        worst_err = max(worst_err, err)
    return FeedforwardResult(samples, worst_excess, worst_err, worst_err / lsb, worst_case)


def presliding_lag_nm(image: ControllerImage) -> float:
    """How far the fixed pre-sliding state may trail the float one (N·m): its shape table is
    interpolated linearly, exact between samples for Dahl's exponent 1 but not for v**i with
    i < 1, whose slope is infinite at v = 0. Away from the bound (v above one table step) both
    move alike; the float state can reach the bound (in finite travel, for i < 1) while the
    fixed one is still inside the first step, v < 1/(N-1), which is at most 2·f_max/(N-1) of
    torque from the bound; from there the fixed state closes in exponentially. 0 without
    PRESLIDING."""
    if not image.flags & FeatureFlag.PRESLIDING:
        return 0.0
    f_max = max(image.design.cw.f_max, image.design.ccw.f_max)
    return 2.0 * f_max / (image.coefficients.lut_points - 1)


def output_bound_nm(image: ControllerImage) -> float:
    """The derived bound on |command_fixed - command_float| with matching decisions (N·m):
    feed-forward tolerance (largest direction), the pre-sliding state's lag
    (:func:`presliding_lag_nm`), and 1 Q15 LSB for the PID terms and the final Q31 -> Q15
    rounding (docs/controller.md, "Fixed vs float", derives the PID share as < 0.5 LSB).
    """
    lsb = image.header.scalings.torque_fs_nm / (1 << 15)
    return (max(feedforward_tolerance_nm(image, 1), feedforward_tolerance_nm(image, -1))
            + presliding_lag_nm(image) + lsb)


@dataclass(frozen=True)
class ControllerResult:
    ticks: int
    compared_ticks: int
    decision_mismatch_ticks: int
    worst_error_nm: float
    worst_error_lsb: float
    bound_nm: float
    worst_at: str
    worst_feedforward_error_nm: float
    feedforward_tolerance_nm: float

    @property
    def within_bound(self) -> bool:
        return bool(self.worst_error_nm <= self.bound_nm
                    and self.worst_feedforward_error_nm <= self.feedforward_tolerance_nm)


def _inputs_to_float(image: ControllerImage, inp: TickInput) -> tuple[float, int, float, float]:
    s = image.header.scalings
    ref = (s.torque_from_q15(inp.ref) if inp.mode == ControlMode.TORQUE
           else s.speed_from_q31(inp.ref))
    return (s.speed_from_q31(inp.gyro_q31), inp.mode, ref, s.angle_from_units(inp.pos_ref),
            s.speed_from_q31(inp.base_rate_q31))


def compare_controller(image: ControllerImage, params: ControllerParams,
                       runs: dict[str, list[TickInput]]) -> ControllerResult:
    """Replay input sequences through both controllers; worst command error (N·m)."""
    s = image.header.scalings
    lsb = s.torque_fs_nm / (1 << 15)
    ticks = compared = mismatched = 0
    worst, worst_at, worst_ff = 0.0, "", 0.0
    for name, inputs in runs.items():
        fixed = FcpidController(image)
        ref = FloatFcpid(params, period_s=s.period_s)
        for n, inp in enumerate(inputs):
            cmd = fixed.tick(inp.gyro_q31, inp.mode, inp.ref, inp.pos_ref, inp.base_rate_q31)
            u = ref.tick(*_inputs_to_float(image, inp))
            ticks += 1
            same_branch = (fixed.static_active == ref.static_active
                           and (fixed.static_ticks == ref.static_ticks or not ref.static_active))
            if inp.mode in (ControlMode.SPEED, ControlMode.POSITION):
                same_branch = same_branch and (fixed.u_g_q31 == 0) == (ref.u_g == 0.0)
            if not same_branch:
                mismatched += 1
                continue
            compared += 1
            worst_ff = max(worst_ff, abs(s.torque_from_q15(fixed.ff_q15) - ref.ff))
            err = abs(s.torque_from_q15(cmd) - u)
            if err > worst:
                worst, worst_at = err, f"{name} tick {n}"
    return ControllerResult(ticks, compared, mismatched, worst, worst / lsb,
                            output_bound_nm(image), worst_at, worst_ff,
                            min(feedforward_tolerance_nm(image, 1),
                                feedforward_tolerance_nm(image, -1))
                            + presliding_lag_nm(image))


TUNING_RECORD = ROOT / "docs" / "results" / "tune_reference.json"


def observer_params() -> ControllerParams:
    """The observer preset on the reference: Table 1 with the gains ``fcpid tune`` found on
    the reference axis (its recorded run), and the observer's process noise and derivative
    share as its rule picks them for those gains (what ``fcpid tune -o`` writes)."""
    tuned = json.loads(TUNING_RECORD.read_text())
    base = load_params(REFERENCE_PARAMS)
    params = replace(base, **{k: tuned[k] for k in ("kp", "ki", "kd", "t_f", "kpos",
                                                     "loop_bandwidth_hz")})
    params, _ = with_observer_tuning(params, quantized_header(params).scalings)
    return params.with_features(FeatureFlag.fcpid_observer())


def observer_bound_nm(image: ControllerImage, params: ControllerParams) -> dict[str, float]:
    """The derived closed-loop bound on |command_fixed - command_float| (N·m) and its terms.

    Per tick the fixed controller's command differs from the float one's by at most
    :func:`output_bound_nm` (feed-forward, pre-sliding, PID terms and the final rounding,
    whose error also enters the observer's model input); each observer state's prediction
    differs by the quantisation of its coefficients times the largest value of what they
    multiply (the speeds up to the speed limit, the friction and its rate per tick up to the
    bound and twice the bound: the rate is not enforced, but a larger one would move the
    estimate across the whole bound in one tick; the model input up to the torque limit plus
    the largest feed-forward), the gains' quantisation times the largest innovation, plus half
    a Q31 LSB per product. The closed loop passes an error of e per tick to the command as at most
    gain·e (:func:`command_error_gains`, in normalised units)."""
    s = image.header.scalings
    o = image.observer
    m = OBSERVER_MAX_STATES
    model = observer_model(params.observer, s)
    n = o.states
    speed_limit = params.speed_limit_rad_s / s.speed_fs_rad_s
    bound = o.bound_q31 / 2 ** 31
    largest = [{"f": bound, "r": 2 * bound}.get(name, speed_limit) for name in model.names]
    # the model input is the command less the look-up feed-forward: at most the torque limit
    # plus the largest feed-forward (the pre-sliding state is bounded by eq 7, below f_max)
    f_max = max(params.cw.f_max, params.ccw.f_max, params.cw.f_k + params.cw.m_v
                * params.speed_limit_rad_s, params.ccw.f_k + params.ccw.m_v
                * params.speed_limit_rad_s)
    u_max = (params.torque_limit_nm + f_max) / s.torque_fs_nm
    gains = kalman_gains(model, params.observer, s)
    innovation_max = 2 * speed_limit  # the gyro and the measured state, each within the limit
    q = 2.0 ** -GAIN_FRAC_BITS

    def error(quantised: int, exact: float) -> float:
        return abs(quantised * q - exact)

    state_errors = []
    for i in range(n):
        e = sum(error(o.phi_q23[i * m + j], model.phi[i, j]) * largest[j] for j in range(n))
        e += (error(o.gamma_prev_q23[i], model.gamma_prev[i])
              + error(o.gamma_new_q23[i], model.gamma_new[i])) * u_max
        e += max(error(o.gain_q23[i], gains[0][i]), error(o.rest_gain_q23[i], gains[1][i])) \
            * innovation_max  # the correction's gain, moving or at rest
        e += (n + 3) * 0.5 * 2.0 ** -31  # the prediction's products and the correction's
        state_errors.append(e)
    loop_gains = command_error_gains(params, s)
    command = output_bound_nm(image)
    from_states = float(np.dot(loop_gains[1:], state_errors)) * s.torque_fs_nm
    return {"command_error_gain": float(loop_gains[0]), "controller_bound_nm": command,
            "observer_states_nm": from_states,
            "bound_nm": loop_gains[0] * command + from_states}


@dataclass(frozen=True)
class ObserverResult:
    ticks: int
    worst_error_nm: float
    worst_error_lsb: float
    bound_nm: float
    bound_terms: dict

    @property
    def within_bound(self) -> bool:
        return bool(self.worst_error_nm <= self.bound_nm)


def compare_observer(image: ControllerImage, params: ControllerParams, seeds: int = 5,
                     ticks: int = 2160) -> ObserverResult:
    """Fixed and float, each in its own loop around the same linear axis, the same noise."""
    s = image.header.scalings
    o = params.observer
    lag = math.exp(-2 * math.pi * o.gyro_bandwidth_hz * s.period_s)
    k = s.period_s / o.inertia_kg_m2
    lsb = s.torque_fs_nm / (1 << 15)
    half = round(0.18 / s.period_s)
    amplitude = math.radians(0.2)
    worst = 0.0
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        axes = [[0.0, 0.0], [0.0, 0.0]]  # (speed, gyro state) per loop
        fixed, float_ctl = FcpidController(image), FloatFcpid(params, period_s=s.period_s)
        for n in range(ticks):
            ref = s.speed_to_q31(amplitude if (n // half) % 2 == 0 else -amplitude)
            noise = rng.normal(0.0, o.gyro_noise_rad_s)
            gyro = s.speed_to_q31(axes[0][1] + noise)
            cmd = s.torque_from_q15(fixed.tick(gyro, ControlMode.SPEED, ref))
            u = float_ctl.tick(s.speed_from_q31(s.speed_to_q31(axes[1][1] + noise)),
                               ControlMode.SPEED, s.speed_from_q31(ref))
            worst = max(worst, abs(cmd - u))
            for axis, torque in ((axes[0], cmd), (axes[1], u)):
                friction = 0.12 + 0.03 * axis[0]  # constant and viscous: a linear axis
                axis[1] = lag * axis[1] + (1 - lag) * axis[0]
                axis[0] += k * (torque - friction)
    terms = observer_bound_nm(image, params)
    return ObserverResult(seeds * ticks, worst, worst / lsb, terms["bound_nm"], terms)


def vector_runs(image_name: str) -> dict[str, list[TickInput]]:
    """Inputs of the float-comparable conformance sequences of one vector image."""
    runs = {}
    for seq in FLOAT_COMPARABLE:
        path = VECTORS / f"{image_name}__{seq}.csv"
        if path.exists():
            runs[seq] = read_vector(path).inputs
    return runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random-ticks", type=int, default=1_000_000)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    designs = vector_params(load_params(REFERENCE_PARAMS))
    report: dict = {}
    ok = True
    for name in ("fcpid", "pid", "presliding", "presliding_tight"):
        image = parse_image((VECTORS / f"{name}.fcpimg").read_bytes())
        params = designs[name][0]
        entry: dict = {}
        if name == "fcpid":
            ff = compare_feedforward(image, params, args.random_ticks)
            entry["feedforward"] = {**vars(ff), "within_tolerance": ff.within_tolerance}
            ok &= ff.within_tolerance
        res = compare_controller(image, params, vector_runs(name))
        entry["controller"] = {**vars(res), "within_bound": res.within_bound}
        ok &= res.within_bound
        report[name] = entry
    params = observer_params()
    observed = compare_observer(build_controller_image(params), params)
    report["observer"] = {"closed_loop": {**vars(observed), "within_bound":
                                          observed.within_bound}}
    ok &= observed.within_bound
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
