"""Friction identification (paper §3.2) and the axis's inertia and gyro lag, as drive-side
sequences evaluated from telemetry (:func:`identify`; the tests and how each is judged:
:mod:`~host.identification.identifier`; the fits: :mod:`~host.identification.presliding`,
:mod:`~host.identification.sweep`, :mod:`~host.identification.stribeck`,
:mod:`~host.identification.axis`; the limits: :mod:`~host.identification.options`; the typed
outcome: :mod:`~host.identification.result`; the params and files it gives:
:mod:`~host.identification.report`; tune, identify and build in one:
:mod:`~host.identification.pipeline`)."""

from host.identification.identifier import identify
from host.identification.options import IdentifyOptions
from host.identification.result import Identification

__all__ = ["Identification", "IdentifyOptions", "identify"]
