"""What ``fcpid image inspect`` reports: header, parameters, segment-model constants, the
feed-forward curves evaluated through the fixed-point tick path (not the float model), and the
signature; and the reading of an image file every command that takes one does."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.controller import FcpidController
from firmware_sim.friction_q15 import presliding_step_q31, static_zone_q15, stribeck_q15
from host.coefficients import decode_coefficients
from host.design import SegmentFrictionModel
from host.params import ParamsError
from protocol.image import (
    KD_SHARE_ONE_Q15,
    OBSERVER_MAX_STATES,
    ControllerImage,
    FeatureFlag,
    image_trailer,
    parse_image,
)
from protocol.scaling import GAIN_FRAC_BITS, TICK_FRAC_BITS, dequantize

STATIC_GRID_POINTS = 101


def default_t_yh(image: ControllerImage, direction: str) -> float:
    """The stated t_yh for k3 when none is given: eq 12 with u_in = f_max of that direction."""
    f = getattr(image.design, direction)
    return image.design.lambda_j / math.sqrt(f.f_max)


def speed_grid(image: ControllerImage) -> list[float]:
    """Speeds (rad/s) covering ±10·omega_s finely and log-spaced up to full scale, both signs."""
    s = image.header.scalings
    ws = max(image.design.cw.omega_s, image.design.ccw.omega_s)
    fine = np.linspace(0.0, 10.0 * ws, 101)[1:]
    coarse = np.geomspace(10.0 * ws, s.speed_fs_rad_s * (1 - 1e-9), 40)[1:]
    positive = np.unique(np.concatenate([fine, coarse]))
    return [float(x) for x in np.concatenate([-positive[::-1], [0.0], positive])]


def feedforward_curves(image: ControllerImage) -> dict[str, Any]:
    """Steady-state (dynamic-zone) and static-zone feed-forward torque, from the integer path."""
    ctl = FcpidController(image)
    s = image.header.scalings
    speeds = speed_grid(image)
    torque = []
    for w in speeds:
        sign = (w > 0) - (w < 0)
        q = ctl.feedforward_q15(sign, s.speed_to_q31(w), None, 0) if sign else 0
        torque.append(s.torque_from_q15(q))
    # t_yh of (grid - 1) ticks makes every grid point an exact tick count.
    t_yh_q16 = (STATIC_GRID_POINTS - 1) << TICK_FRAC_BITS
    c = image.coefficients
    static = {"t_over_tyh": [i / (STATIC_GRID_POINTS - 1) for i in range(STATIC_GRID_POINTS)]}
    for label, d in (("cw", c.cw), ("ccw", c.ccw)):
        sign = 1 if label == "cw" else -1
        static[f"torque_nm_{label}"] = [
            sign * s.torque_from_q15(static_zone_q15(image.sigmoid, d.f_max_q15, i, t_yh_q16) or 0)
            for i in range(STATIC_GRID_POINTS)
        ]
    return {"speed_rad_s": speeds, "torque_nm": torque, **static}


PRESLIDING_GRID_POINTS = 121
PRESLIDING_SPEED_OMEGA_S = 1.0
"""The pre-sliding curves are evaluated at the estimated speed omega_s of each direction."""


def presliding_curves(image: ControllerImage) -> dict[str, Any]:
    """The PRESLIDING feed-forward state through the integer path (``presliding_step_q31``),
    per direction: from rest over three pre-sliding ranges of travel, then the reversal from
    that state back over six, at the estimated speed omega_s (where eq 7's bound is
    e^-1 of the Stribeck excess above f_k). Travel in rad, torque in N·m (signed)."""
    s = image.header.scalings
    c = image.coefficients
    out: dict[str, Any] = {"speed_omega_s": PRESLIDING_SPEED_OMEGA_S}
    for label, sign in (("cw", 1), ("ccw", -1)):
        d, table, back_d, back_table = ((c.cw, image.stribeck_cw, c.ccw, image.stribeck_ccw)
                                        if sign > 0 else
                                        (c.ccw, image.stribeck_ccw, c.cw, image.stribeck_cw))
        f = getattr(image.design, label)
        stiffness = getattr(image.design, f"presliding_stiffness_{label}")
        w = PRESLIDING_SPEED_OMEGA_S * f.omega_s
        w_q31 = s.speed_to_q31(w)
        per_tick = s.speed_from_q31(w_q31) * s.period_s
        span = 3.0 * f.f_max / stiffness if stiffness > 0 else 0.0
        ticks = max(1, round(span / per_tick / (PRESLIDING_GRID_POINTS - 1)))
        state, travel, torque = 0, [0.0], [0.0]
        bound = stribeck_q15(table, d, w_q31) << 16
        back_bound = stribeck_q15(back_table, back_d, w_q31) << 16
        for k in range(1, 3 * PRESLIDING_GRID_POINTS - 2):
            for _ in range(ticks):
                if k < PRESLIDING_GRID_POINTS:
                    state = presliding_step_q31(state, sign * w_q31, bound, d.presliding_k_q23,
                                                image.presliding_shape)
                else:
                    state = presliding_step_q31(state, -sign * w_q31, back_bound,
                                                back_d.presliding_k_q23, image.presliding_shape)
            x = k if k < PRESLIDING_GRID_POINTS else 2 * (PRESLIDING_GRID_POINTS - 1) - k
            travel.append(sign * x * ticks * per_tick)
            torque.append(s.torque_from_q31(state))
        out[label] = {"stiffness_nm_per_rad": stiffness, "travel_rad": travel,
                      "torque_nm": torque}
    return out


def image_report(image: ControllerImage, t_yh_s: float | None = None) -> dict[str, Any]:
    """The JSON document of ``fcpid image inspect`` (SI units; raw integers under ``raw``)."""
    h, c, design = image.header, image.coefficients, image.design
    s = h.scalings
    g = s.speed_gain_scale
    friction = {}
    for label in ("cw", "ccw"):
        f = getattr(design, label)
        model = SegmentFrictionModel(f, design.f_yh, design.lambda_j)
        t_yh = t_yh_s if t_yh_s is not None else default_t_yh(image, label)
        friction[label] = {
            "f_max": f.f_max, "f_k": f.f_k, "omega_s": f.omega_s, "m_v": f.m_v,
            "t_yh_s": t_yh, "k1": model.k1, "k2": model.k2, "k3": model.k3(t_yh),
        }

    def gain(raw: int) -> float:
        return dequantize(raw, GAIN_FRAC_BITS) / g

    period = s.period_s
    return {
        "format_version": h.format_version,
        "crc32": f"0x{image.crc32:08x}",
        "size_bytes": len(image.to_bytes()),
        "hardware_id": h.hardware_id,
        "axis_id": h.axis_id,
        "period_s": period,
        "speed_fs_rad_s": s.speed_fs_rad_s,
        "torque_fs_nm": s.torque_fs_nm,
        "features": sorted(f.name.lower() for f in FeatureFlag if c.flags & f),
        "lut_points": c.lut_points,
        "security_counter": h.security_counter,
        "friction": friction,
        "f_yh": design.f_yh,
        "lambda_j": design.lambda_j,
        "presliding": {"stiffness_cw_nm_per_rad": design.presliding_stiffness_cw,
                       "stiffness_ccw_nm_per_rad": design.presliding_stiffness_ccw,
                       "dahl_exponent": design.dahl_exponent,
                       "gain_cw": dequantize(c.cw.presliding_k_q23, GAIN_FRAC_BITS),
                       "gain_ccw": dequantize(c.ccw.presliding_k_q23, GAIN_FRAC_BITS),
                       "curves": presliding_curves(image)},
        "controller": decode_coefficients(c, s),
        "observer": observer_report(image),
        "feedforward": feedforward_curves(image),
        "raw": {**{k: v for k, v in vars(c).items() if isinstance(v, int)},
                **{f"{label}.{k}": v for label in ("cw", "ccw")
                   for k, v in vars(getattr(c, label)).items()}},
    }


def observer_report(image: ControllerImage) -> dict[str, Any]:
    """The observer section as the tick runs it: its design values (SI), its layout, the
    estimate's clamp (N·m), the share of the PID's derivative gain its loop runs and that
    gain (N·m·s²/rad), and the
    dequantised model and gain (the states' normalised units:
    speeds of full-scale speed, torques of full-scale torque, the friction's rate per tick;
    docs/controller.md, "The friction observer"); ``states`` 0 when the image has none."""
    o, d = image.observer, image.design.observer
    n, m = o.states, OBSERVER_MAX_STATES

    def q23(values: tuple[int, ...]) -> list[float]:
        return [dequantize(v, GAIN_FRAC_BITS) for v in values[:n]]

    s = image.header.scalings
    return {
        "states": n, "measured_state": o.measured, "disturbance_state": o.disturbance,
        "start_mask": o.start_mask,
        "bound_nm": s.torque_from_q31(o.bound_q31),
        # the share of the PID's derivative gain its loop runs, and that gain, N·m·s²/rad
        "kd_share": o.kd_share_q15 / KD_SHARE_ONE_Q15,
        "kd": dequantize(image.coefficients.kd_t_q23, GAIN_FRAC_BITS) * s.torque_fs_nm
        / s.speed_fs_rad_s * s.period_s * o.kd_share_q15 / KD_SHARE_ONE_Q15,
        "design": dict(vars(d)),
        "phi": [q23(o.phi_q23[i * m:i * m + n]) for i in range(n)],
        "gamma_prev": q23(o.gamma_prev_q23), "gamma_new": q23(o.gamma_new_q23),
        "gain": q23(o.gain_q23),
    }


def read_image_file(path: str | Path) -> bytes:
    """The bytes of an image file, verified as an image (a signature trailer in form only).

    A missing or unreadable file is a :class:`ParamsError` (a one-line usage error); a corrupt
    one raises :class:`protocol.image.ImageError` from :func:`parse_image`."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ParamsError(f"{path}: no such file") from None
    except OSError as exc:
        raise ParamsError(f"{path}: cannot read ({exc.strerror})") from None
    parse_image(data)
    return data


def signature_report(data: bytes, public_key_path: str | None = None) -> dict[str, Any]:
    """Whether an image file is signed and by which key; for a signed one, ``defect``: why
    its signature can verify under no key (None when its form is sound: only a key can tell
    more); checked against a public key file when one is given (``check``: a
    :class:`protocol.signing.SignatureCheck` value)."""
    from host.keys import load_public_key
    from protocol.signing import check_signature, fingerprint, key_hash, signature_defect

    trailer = image_trailer(data)
    signed = trailer is not None and trailer.signature is not None
    report: dict[str, Any] = {
        "signed": signed,
        "key_fingerprint": fingerprint(trailer.key_hash) if signed else None,
        "key_hash": trailer.key_hash.hex() if signed else None,
        "trailer_bytes": trailer.size if trailer is not None else 0,
    }
    if signed:
        report["defect"] = signature_defect(trailer.signature)
    if public_key_path is not None:
        public = load_public_key(Path(public_key_path))
        report["check"] = check_signature(data, public).value
        report["checked_with"] = f"{public_key_path} ({fingerprint(key_hash(public))})"
    return report
