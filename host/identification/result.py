"""An identification's outcome as a type: the figures the params are made from, each typed
(SI units, magnitudes), and the whole JSON-ready report beside them for the files and the
details nobody computes with (:class:`Identification`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from protocol.image import DIRECTIONS, FrictionParams


@dataclass(frozen=True)
class DirectionFriction:
    """One direction's identified Stribeck friction (N·m, rad/s, N·m·s/rad); ``omega_s`` is
    None where the sweep could not identify it (the identification then failed)."""

    f_max: float
    f_k: float
    omega_s: float | None
    m_v: float

    def params(self) -> FrictionParams:
        """The friction as the params take it (``omega_s`` must have been identified)."""
        if self.omega_s is None:
            raise ValueError("omega_s was not identified")
        return FrictionParams(f_max=self.f_max, f_k=self.f_k, omega_s=self.omega_s, m_v=self.m_v)


@dataclass(frozen=True)
class PreslidingFit:
    """One direction's pre-sliding test: the linear stiffness of the loading branch (N·m/rad,
    None with too few points) and, where it converged, the Dahl fit's initial stiffness
    (N·m/rad) and exponent."""

    stiffness_nm_per_rad: float | None
    dahl_stiffness_nm_per_rad: float | None = None
    dahl_exponent: float | None = None


@dataclass(frozen=True)
class AxisFigures:
    """The inertia and gyro-lag test: inertia (kg·m²), the gyro's one-pole bandwidth (Hz) and
    delay (samples), each None where not measured; ``gyro_at_limit``: the gyro's fit ended at
    the edge of the grid it tried (a bound, not a measurement)."""

    inertia_kg_m2: float | None
    gyro_bandwidth_hz: float | None
    gyro_delay_samples: int | None
    gyro_at_limit: bool = False


@dataclass
class Identification:
    """What an identification measured: the friction per direction, the static zone's
    figures (``f_yh`` the eq 12 threshold fraction, ``lambda_j``, the longest start-up in s),
    the pre-sliding fits (None without the test), the axis figures (None without the test),
    the error that stopped it (None: identified) and its warnings. ``report`` is the whole
    JSON-ready report (SI units; keys starting ``_`` hold raw traces, left out of the file),
    the record: the typed figures are read from it once (:meth:`from_report`), ``error`` and
    ``warnings`` each time; :func:`host.identification.report.write_outputs` adds to it."""

    cw: DirectionFriction
    ccw: DirectionFriction
    f_yh: float
    lambda_j: float
    t_yh_longest_s: float | None
    presliding: dict[str, PreslidingFit] | None
    axis: AxisFigures | None
    report: dict[str, Any] = field(repr=False)

    @property
    def error(self) -> str | None:
        """Why the identification failed (the report's ``error``), None when it did not."""
        error = self.report.get("error")
        return None if error is None else str(error)

    @property
    def warnings(self) -> list[str]:
        """The warnings the identification and its design steps gave, in order."""
        return list(self.report.get("warnings", []))

    def friction(self, direction: str) -> DirectionFriction:
        """``cw`` or ``ccw``'s friction."""
        return self.cw if direction == "cw" else self.ccw

    @classmethod
    def from_report(cls, report: dict[str, Any]) -> Identification:
        """The typed figures of a report dictionary (the identifier's, or a ``report.json``
        read back)."""
        return cls(
            cw=_friction(report["cw"]), ccw=_friction(report["ccw"]),
            f_yh=float(report["f_yh"]), lambda_j=float(report["lambda_j"]),
            t_yh_longest_s=_optional(report.get("t_yh_longest_s")),
            presliding=_presliding(report.get("presliding")),
            axis=_axis(report), report=report)


def _optional(value: Any) -> float | None:
    return None if value is None else float(value)


def _friction(r: dict[str, Any]) -> DirectionFriction:
    return DirectionFriction(f_max=float(r["f_max"]), f_k=float(r["f_k"]),
                             omega_s=_optional(r["omega_s"]), m_v=float(r["m_v"]))


def _presliding(tests: dict[str, Any] | None) -> dict[str, PreslidingFit] | None:
    if not tests:
        return None
    fits = {}
    for d in DIRECTIONS:
        dahl = tests[d].get("dahl")
        fits[d] = PreslidingFit(
            stiffness_nm_per_rad=_optional(tests[d].get("stiffness_nm_per_rad")),
            dahl_stiffness_nm_per_rad=None if dahl is None else float(
                dahl["stiffness_nm_per_rad"]),
            dahl_exponent=None if dahl is None else float(dahl["exponent"]))
    return fits


def _axis(report: dict[str, Any]) -> AxisFigures | None:
    if "inertia" not in report and "gyro" not in report:
        return None
    gyro = report.get("gyro", {})
    delay = gyro.get("delay_samples")
    return AxisFigures(
        inertia_kg_m2=_optional(report.get("inertia", {}).get("inertia_kg_m2")),
        gyro_bandwidth_hz=_optional(gyro.get("bandwidth_hz")),
        gyro_delay_samples=None if delay is None else int(delay),
        gyro_at_limit=bool(gyro.get("at_limit", False)))
