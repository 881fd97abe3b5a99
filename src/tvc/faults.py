"""Fault kinds and the actions the configuration assigns them, defined once.

Shared by the configuration (``control.fault_actions`` keys and values are validated against them), the
supervisor, the tick, the MAVLink device (failure flags), telemetry (schema enums) and review. The faults'
conditions and default actions are tabled in docs/faults.md.
"""

from __future__ import annotations

import enum


class FaultKind(enum.Enum):
    """What the supervisor detects; conditions and default actions are tabled in docs/faults.md."""

    SILENT = "silent"
    ACTUATOR_FAULT = "actuator_fault"
    OUT_OF_STROKE = "out_of_stroke"
    SENSOR_JUMP = "sensor_jump"
    SENSOR_STUCK = "sensor_stuck"
    FK_FAILURE = "fk_failure"
    BUS_ERROR = "bus_error"


class FaultAction(enum.Enum):
    """What the service does while a fault is active: hold the lengths, or disable the actuators (brakes)."""

    HOLD = "hold"
    DISABLE = "disable"


class SetpointTimeoutAction(enum.Enum):
    """What the service does when the setpoint stream stops: go to neutral (smoothly) or hold the tilt."""

    NEUTRAL = "neutral"
    HOLD = "hold"
