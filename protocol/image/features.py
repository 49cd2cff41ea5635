"""The image's feature flags: which additions of the paper's FCPID (and beyond it) the tick
runs, what each one does, and the controller presets by name."""

from __future__ import annotations

import enum


class FeatureFlag(enum.IntFlag):
    """Independently switchable additions to the eq 13 PID (image ``flags`` field); what each
    does: :data:`FEATURE_DOCS`."""

    FEEDFORWARD = 0x0001
    STATIC_ZONE = 0x0002
    VARIABLE_INTEGRAL = 0x0004
    INCOMPLETE_DERIVATIVE = 0x0008
    ACCEL_FEEDBACK = 0x0010
    ANTI_WINDUP = 0x0020
    BASE_RELATIVE = 0x0040
    PRESLIDING = 0x0080
    BASE_DIRECT = 0x0100
    OBSERVER = 0x0200

    @classmethod
    def fcpid(cls) -> FeatureFlag:
        """The paper's FCPID: every addition of eqs 2-18, with the static zone (eqs 11-12)
        and the base-relative feed-forward speed."""
        return (cls.FEEDFORWARD | cls.STATIC_ZONE | cls.VARIABLE_INTEGRAL
                | cls.INCOMPLETE_DERIVATIVE | cls.ACCEL_FEEDBACK | cls.ANTI_WINDUP
                | cls.BASE_RELATIVE)

    @classmethod
    def fcpid_presliding(cls) -> FeatureFlag:
        """The paper's design with the pre-sliding feed-forward in place of the static zone,
        and the direct base-rate path."""
        return (cls.fcpid() & ~cls.STATIC_ZONE) | cls.PRESLIDING | cls.BASE_DIRECT

    @classmethod
    def fcpid_observer(cls) -> FeatureFlag:
        """Beyond the paper: the eq 13 PID (its integral replaced by the observer's estimate)
        with the friction observer, and of the look-up feed-forward the parts an ablation
        keeps: the pre-sliding state on the base-relative speed, the base rate subtracted
        after G_q (docs/controller.md, "The friction observer")."""
        return (cls.OBSERVER | cls.FEEDFORWARD | cls.PRESLIDING | cls.BASE_RELATIVE
                | cls.BASE_DIRECT)

    @classmethod
    def every(cls) -> FeatureFlag:
        """Every defined bit (what an image may set)."""
        return cls(sum(cls))

    @classmethod
    def pid_baseline(cls) -> FeatureFlag:
        """Every addition off: the traditional PID of eq 13."""
        return cls(0)


FEATURE_DOCS: dict[FeatureFlag, str] = {
    FeatureFlag.FEEDFORWARD: "friction feed-forward from the reference (Fig. 1b), dynamic zone "
                             "eq 7",
    FeatureFlag.STATIC_ZONE: "static-zone sigmoid (eqs 2-6) for t <= t_yh after start-up "
                             "(eqs 11-12)",
    FeatureFlag.VARIABLE_INTEGRAL: "variable-speed integral (eqs 14-15)",
    FeatureFlag.INCOMPLETE_DERIVATIVE: "first-order filtered derivative (eq 16, recursive form)",
    FeatureFlag.ACCEL_FEEDBACK: "nonlinear acceleration negative feedback (eq 17)",
    FeatureFlag.ANTI_WINDUP: "integrator clamped to the torque limit and frozen while the "
                             "output saturates",
    FeatureFlag.BASE_RELATIVE: "feed-forward on the speed relative to the base: the reference "
                               "minus the base rate the drive estimates from gyro and encoder "
                               "(friction acts on the relative speed; Exp. 3)",
    FeatureFlag.PRESLIDING: "beyond the paper: in place of the static zone, a pre-sliding state "
                            "driven by the estimated speed's travel (a Dahl law bounded by eq 7 "
                            "at the estimated speed), continuous through reversals",
    FeatureFlag.BASE_DIRECT: "with base_relative: the base-rate estimate is subtracted after "
                             "G_q, not passed through it (a measurement, not a command the "
                             "closed loop still has to follow, so G_q's lag is not added to "
                             "the estimator's own)",
    FeatureFlag.OBSERVER: "beyond the paper: a discrete disturbance observer (the axis's "
                          "inertia, motor, actuation delay and gyro in its model, a "
                          "steady-state Kalman gain) estimates the friction the look-up "
                          "feed-forward leaves, and its bounded estimate is added to the "
                          "command in speed and position mode",
}
"""What each feature flag does (the params reference, docs/controller.md, quotes it)."""

FEATURE_PRESETS: dict[str, FeatureFlag] = {
    "pid": FeatureFlag.pid_baseline(),
    "fcpid": FeatureFlag.fcpid(),
    "fcpid-presliding": FeatureFlag.fcpid_presliding(),
    "fcpid-observer": FeatureFlag.fcpid_observer(),
}
"""The controller presets by the name a user gives (``--controller``): the eq 13 baseline,
the paper's FCPID as printed, and the paper's design with the pre-sliding feed-forward in
place of the static zone (beyond the paper). One image holds what all three need; they
differ only in its ``flags``."""
