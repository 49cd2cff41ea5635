"""Commissioning an axis, written once: tune the speed loop, identify the friction and the
axis with the PID baseline running, make the identified params and their image. The engine
(a drive over the bus, the embedded emulator, the co-simulation) comes in as the two steps
only it can do; ``fcpid identify``, ``fcpid demo`` and campaigns all run this."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from host.identification.report import add_observer_design, axis_errors, identified_params
from host.identification.result import Identification
from host.image_builder import build_controller_image
from host.params import ControllerParams, ParamsError
from protocol.image import ControllerImage, FeatureFlag


class IdentificationError(RuntimeError):
    """The identification ran but could not identify the friction: ``result`` (its report
    says why) and ``tuned``, the params it ran with."""

    def __init__(self, result: Identification, tuned: ControllerParams) -> None:
        super().__init__(f"identification: {result.error}")
        self.result = result
        self.tuned = tuned


@dataclass(frozen=True)
class Commissioned:
    """What commissioning gives: ``tuned``, the params the identification ran with (the base
    with the tuned gains); ``identification``; ``params``, the identified params (friction,
    static zone, pre-sliding, observer figures; the gains of ``tuned``)."""

    tuned: ControllerParams
    identification: Identification
    params: ControllerParams

    def image(self) -> ControllerImage:
        """The image of the identified params (their own feature flags)."""
        return build_controller_image(self.params)


def pid_baseline_image(params: ControllerParams) -> ControllerImage:
    """The image an identification runs: ``params``' gains with every addition off (eq 13)."""
    return build_controller_image(params.with_features(FeatureFlag.pid_baseline()))


def commission(base: ControllerParams,
               identify: Callable[[ControllerParams], Identification],
               tune: Callable[[ControllerParams], ControllerParams] | None = None,
               truth: dict[str, Any] | None = None) -> Commissioned:
    """``tune(base)`` (None: ``base``'s gains as they are), then ``identify(tuned)`` on the
    engine running the tuned PID baseline; the report gets the emulator's ``truth`` (with
    the axis figures' errors against it) and the observer's design from the measured axis.
    Raises :class:`IdentificationError` when the friction was not identified, or its figures
    make no valid params (the report's ``error`` says which), with the result and the tuned
    params on the exception: nothing measured is lost."""
    tuned = base if tune is None else tune(base)
    result = identify(tuned)
    if truth is not None:
        result.report["truth"] = truth
        result.report["axis_errors"] = axis_errors(result)
    add_observer_design(result, tuned)
    if result.error is None:
        try:
            return Commissioned(tuned, result, identified_params(result, tuned))
        except ParamsError as exc:  # figures no params file may hold: the measurement is kept
            result.report["error"] = f"the identified figures make no valid params: {exc}"
    raise IdentificationError(result, tuned)
