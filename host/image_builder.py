"""Turn a design (ControllerParams) into a controller image: sample the LUTs, quantise.

The header scalings are quantised first (integer ns, µrad/s, µN·m) and every coefficient is then
computed from that quantised header, so the host and the drive interpret the integers the same
way. Quantisation rounds to nearest (ties up) and refuses values that do not fit, naming them.
"""

from __future__ import annotations

import math

from host.coefficients import encode_coefficients
from host.design import models, static_shape, stribeck_magnitude
from host.observer_model import observer_coefficients
from host.params import ControllerParams, ParamsError
from protocol.image import (
    MAX_LUT_POINTS,
    ControllerCoefficients,
    ControllerImage,
    DesignRecord,
    DirectionCoefficients,
    FeatureFlag,
    FrictionParams,
    ImageHeader,
    ObserverCoefficients,
    ObserverDesign,
)
from protocol.scaling import (
    GAIN_FRAC_BITS,
    INT16_MAX,
    INT32_MAX,
    LUT_POINTS_DEFAULT,
    Q15_FRAC_BITS,
    Q31_FRAC_BITS,
    STRIBECK_LUT_SPAN,
    ScalingError,
    Scalings,
    quantize,
)


def stribeck_lut_span_rad_s(f: FrictionParams) -> float:
    """Speed range covered by the Stribeck LUT (rad/s); eq 9 is used analytically beyond."""
    return STRIBECK_LUT_SPAN * f.omega_s


def stribeck_table(f: FrictionParams, scalings: Scalings, points: int) -> tuple[int, ...]:
    """Q15 samples of |eq 7| on a uniform grid over [0, span] (clamped to [0, INT16_MAX])."""
    span = stribeck_lut_span_rad_s(f)
    values = []
    for i in range(points):
        torque = stribeck_magnitude(f, span * i / (points - 1)) / scalings.torque_fs_nm
        values.append(min(max(math.floor(torque * (1 << Q15_FRAC_BITS) + 0.5), 0), INT16_MAX))
    return tuple(values)


def sigmoid_table(f_yh: float, points: int) -> tuple[int, ...]:
    """Q15 samples of M_sta/f_max (eq 2 normalised) over t/t_yh in [0, 1]; 1.0 -> 32767."""
    return tuple(
        min(math.floor(static_shape(i / (points - 1), f_yh) * (1 << Q15_FRAC_BITS) + 0.5),
            INT16_MAX)
        for i in range(points)
    )


def presliding_shape_table(exponent: float, points: int) -> tuple[int, ...]:
    """Q15 samples of Dahl's shape h(v) = v**i over v in [0, 1] (v = (F_c - s·F)/(2·F_c): half
    the distance left to the bound, normalised); 1.0 -> 32767."""
    return tuple(min(math.floor((i / (points - 1)) ** exponent * (1 << Q15_FRAC_BITS) + 0.5),
                     INT16_MAX) for i in range(points))


def presliding_gain(stiffness_nm_per_rad: float, exponent: float, scalings: Scalings) -> float:
    """PRESLIDING's Dahl gain (the image's ``presliding_k_q23`` before quantisation): Dahl's
    dF/dx = stiffness·(1 - s·F/F_c)**i = stiffness·2**i·h(v) in the tick's units (Q31 torque
    per Q31 speed-tick of travel): 2**i · stiffness · speed_fs · T / torque_fs."""
    return (2.0 ** exponent * stiffness_nm_per_rad * scalings.speed_fs_rad_s
            * scalings.period_s / scalings.torque_fs_nm)


def lut_index_scale(span_rad_s: float, scalings: Scalings, points: int) -> tuple[int, int]:
    """(inv_step, shift) with ``(|w_q31| * inv_step) >> shift`` = LUT position in Q16.

    The shift is the largest that keeps ``inv_step`` within int32, for the best resolution.
    """
    step_q31 = span_rad_s / scalings.speed_fs_rad_s * (1 << Q31_FRAC_BITS) / (points - 1)
    inverse = (1 << 16) / step_q31
    shift = 62
    while shift > 0 and math.floor(inverse * (1 << shift) + 0.5) > INT32_MAX:
        shift -= 1
    inv_step = math.floor(inverse * (1 << shift) + 0.5)
    if inv_step <= 0 or inv_step > INT32_MAX:
        raise ParamsError(f"Stribeck LUT span {span_rad_s} rad/s cannot be indexed at this scaling")
    return inv_step, shift


def quantized_header(params: ControllerParams) -> ImageHeader:
    """Integer header scalings for ``params`` (ns, µrad/s, µN·m)."""
    return ImageHeader(
        hardware_id=params.hardware_id,
        axis_id=params.axis_id,
        period_ns=round(params.period_s * 1e9),
        speed_fs_urad_s=round(params.speed_fs_rad_s * 1e6),
        torque_fs_unm=round(params.torque_fs_nm * 1e6),
    )


def direction_coefficients(params: ControllerParams, label: str, scalings: Scalings,
                           lut_points: int) -> DirectionCoefficients:
    """One direction's (``label``: "cw" or "ccw") friction coefficients: eq 7's levels (Q15),
    the viscous slope and the pre-sliding gain (Q8.23), the Stribeck table's index scale;
    ScalingError naming the TOML key of a value that does not fit."""
    f = getattr(params, label)
    stiffness = getattr(params, f"presliding_stiffness_{label}")
    s = scalings
    inv_step, shift = lut_index_scale(stribeck_lut_span_rad_s(f), s, lut_points)
    return DirectionCoefficients(
        f_max_q15=s.torque_to_q15(f.f_max, f"friction.{label}.f_max"),
        f_k_q15=s.torque_to_q15(f.f_k, f"friction.{label}.f_k"),
        m_v_q23=quantize(f.m_v * s.speed_gain_scale, GAIN_FRAC_BITS, 32,
                         f"friction.{label}.m_v"),
        lut_inv_step=inv_step,
        lut_inv_shift=shift,
        presliding_k_q23=quantize(presliding_gain(stiffness, params.dahl_exponent, s),
                                  GAIN_FRAC_BITS, 32, f"presliding.stiffness_{label}_nm_per_rad"),
    )


def build_controller_image(params: ControllerParams,
                           lut_points: int = LUT_POINTS_DEFAULT) -> ControllerImage:
    """Quantise ``params`` into an image; raises ParamsError naming any unrepresentable value."""
    if not 2 <= lut_points <= MAX_LUT_POINTS:
        raise ParamsError(f"lut_points {lut_points}: a look-up table has 2..{MAX_LUT_POINTS} "
                          "entries")
    if params.t_yh_min_s < params.period_s:
        raise ParamsError(f"static_zone.t_yh_min_s: {params.t_yh_min_s} is shorter than one "
                          f"period ({params.period_s} s)")
    header = quantized_header(params)
    s = header.scalings
    try:
        coefficients = ControllerCoefficients(
            flags=int(params.features),
            lut_points=lut_points,
            **encode_coefficients(params, s),
            cw=direction_coefficients(params, "cw", s, lut_points),
            ccw=direction_coefficients(params, "ccw", s, lut_points),
        )
    except ScalingError as exc:
        raise ParamsError(str(exc)) from None
    cw_model, ccw_model = models(params)
    try:
        observer, observer_design = observer_coefficients(params, s)
    except ParamsError:
        if params.features & FeatureFlag.OBSERVER:
            raise
        # an observer this axis's figures cannot give does not stop the other controllers:
        # the image has none (its OBSERVER flag can then not be set)
        observer, observer_design = ObserverCoefficients(), ObserverDesign()
    return ControllerImage(
        header=header,
        coefficients=coefficients,
        stribeck_cw=stribeck_table(cw_model.friction, s, lut_points),
        stribeck_ccw=stribeck_table(ccw_model.friction, s, lut_points),
        sigmoid=sigmoid_table(params.f_yh, lut_points),
        design=DesignRecord(cw=params.cw, ccw=params.ccw, f_yh=params.f_yh,
                            lambda_j=params.lambda_j,
                            presliding_stiffness_cw=params.presliding_stiffness_cw,
                            presliding_stiffness_ccw=params.presliding_stiffness_ccw,
                            dahl_exponent=params.dahl_exponent,
                            observer=observer_design),
        presliding_shape=presliding_shape_table(params.dahl_exponent, lut_points),
        observer=observer,
    )
