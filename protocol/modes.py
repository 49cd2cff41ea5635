"""Control modes a drive can be commanded into (setpoint frames, sequencer segments)."""

from __future__ import annotations

import enum


class ControlMode(enum.IntEnum):
    """What the per-tick reference means.

    ``DISABLED``: torque zero, controller state reset. ``SPEED``: reference is a Q31 speed.
    ``POSITION``: reference is a Q31 speed feed-forward plus an int64 integrated-angle target for
    the outer position loop. ``TORQUE``: reference is a Q15 torque (open loop, identification).
    """

    DISABLED = 0
    SPEED = 1
    POSITION = 2
    TORQUE = 3
