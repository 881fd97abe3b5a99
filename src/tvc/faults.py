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
    LEG_TRACKING = "leg_tracking"  # a leg that does not follow its target (jammed, or too weak for its load)
    FK_FAILURE = "fk_failure"
    BUS_ERROR = "bus_error"
    DUCT_FOULING = "duct_fouling"  # a lateral load at the duct the model does not explain (a rope, weed)
    LEG_FRICTION = "leg_friction"  # a leg's force follows its speed beyond the model (friction, wear)
    ADAPTER_DEAD = "adapter_dead"  # an adapter's thread ended (an exception escaped) or its process exited
    ADAPTER_WEDGED = "adapter_wedged"  # an adapter made no progress for ``adapters.wedge_timeout_s``


# what the load monitor finds (tvc.control.fouling), not the actuators' health: these alone may be only reported
LOAD_FAULTS = frozenset({FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION})
# the service's supervisor finds these (tvc.service.supervise), each naming its adapter (``Fault.adapter``)
ADAPTER_FAULTS = frozenset({FaultKind.ADAPTER_DEAD, FaultKind.ADAPTER_WEDGED})
# the adapters without which the thruster must not go on: their loss takes it to neutral (the configured action of
# the adapter faults) and withholds systemd's WATCHDOG; the others are reported and restarted
CRITICAL_ADAPTERS = frozenset({"mavlink", "can"})


class FaultAction(enum.Enum):
    """What the service does while a fault is active: hold the lengths, disable the actuators (brakes), go to
    neutral smoothly, or only report it (events, log, MAVLink) and go on; ``report`` is offered for the load faults
    (``LOAD_FAULTS``) only, ``neutral`` for a critical adapter's faults (``ADAPTER_FAULTS``) only."""

    HOLD = "hold"
    DISABLE = "disable"
    REPORT = "report"
    NEUTRAL = "neutral"


class SetpointTimeoutAction(enum.Enum):
    """What the service does when the setpoint stream stops: go to neutral (smoothly) or hold the tilt."""

    NEUTRAL = "neutral"
    HOLD = "hold"
