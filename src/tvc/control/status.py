"""The records that leave the control tick, pure: status, events, estimate, and the enums they use.

One frozen record per thing that crosses a boundary. ``ControlCore.tick`` returns a ``TickStatus`` and a tuple
of events; the service loop adds its own parts (loop statistics, rejected inputs, adapter counters) by building
a new record with ``dataclasses.replace``, never by changing one that was handed on. Telemetry serializes these
records and generates its JSON schemas from them (``tvc.io.records``), so the field names, types and units
written here are the published ones; a field's description is its ``Annotated`` string. ``None`` means "does
not exist (yet)" and is left out of the JSON.

The service state is defined here once; the fault kinds and actions once in ``tvc.faults`` (the configuration
validates with them, and the simulator's configuration must not import the driver's control package).
"""

from __future__ import annotations

import enum
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Annotated, ClassVar

from tvc.faults import FaultAction, FaultKind
from tvc.frozen import quick_init
from tvc.protocol.codec import FirmwareState


class ServiceState(enum.Enum):
    """The driver's state machine; its table is ``tvc.control.modes.TABLE`` (rendered in docs/driver.md)."""

    WAITING = "waiting"
    ENABLING = "enabling"
    ACTIVE = "active"
    HOLD = "hold"
    DISABLED = "disabled"
    ESTOP = "estop"
    STOPPING = "stopping"
    STOPPED = "stopped"


class SetpointChange(enum.Enum):
    RECEIVED = "received"
    LOST = "lost"
    RESUMED = "resumed"


class Severity(enum.Enum):
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


class EventKind(enum.Enum):
    STATE = "state"
    FAULT = "fault"
    FAULT_CLEARED = "fault_cleared"
    SETPOINT = "setpoint"
    ACTUATOR_GAINS = "actuator_gains"


class GainsSource(enum.Enum):
    """Where an actuator's loop gains (for the load feedforward) came from."""

    READ = "read"  # ParamRead at start (or a ParamWrite's answer)
    CONFIGURED = "configured"  # the configured actuator.pid_*, the fallback


@dataclass(frozen=True, slots=True)
class Counts(Mapping[str, int]):
    """Counters by reason (an open set of names), e.g. rejected CAN frames by decode error."""

    items_: tuple[tuple[str, int], ...] = ()

    @classmethod
    def of(cls, counts: Mapping[str, int]) -> Counts:
        return cls(tuple(sorted((str(k), int(v)) for k, v in counts.items())))

    def __getitem__(self, name: str) -> int:
        for k, v in self.items_:
            if k == name:
                return v
        raise KeyError(name)

    def __iter__(self) -> Iterator[str]:
        return (k for k, _ in self.items_)

    def __len__(self) -> int:
        return len(self.items_)


# ---------------------------------------------------------------------- the tick's own records
@dataclass(frozen=True, slots=True)
class Fault:
    kind: Annotated[FaultKind, "what was detected"]
    leg: Annotated[int | None, "0-based leg; left out for the whole service"]
    detail: Annotated[str, "why, in words"]
    adapter: Annotated[str | None, "the adapter an adapter fault is about (mavlink, can, zenoh, mcap, foxglove, script)"] = None


@quick_init
@dataclass(frozen=True, slots=True)
class Estimate:
    """The platform pose from forward kinematics (radians; the tick's own value)."""

    alpha_rad: float
    beta_rad: float
    gamma_rad: float
    p_mm: tuple[float, float, float]
    residual_mm: float


@quick_init
@dataclass(frozen=True, slots=True)
class EstimateView:
    alpha_deg: Annotated[float, "tilt about the pitch axis, from FK"]
    beta_deg: Annotated[float, "tilt about the yaw axis, from FK"]
    gamma_deg: Annotated[float, "parasitic twist, from FK"]
    p_mm: Annotated[tuple[float, float, float], "platform centre in the base frame"]
    residual_mm: Annotated[float, "FK residual"]


@quick_init
@dataclass(frozen=True, slots=True)
class SetpointView:
    mode: Annotated[str, "angle, rate or neutral"]
    origin: Annotated[str, "mavlink, local, script, test ..."]
    alpha_deg: float
    beta_deg: float
    age_s: Annotated[float, "time since it arrived"]


@quick_init
@dataclass(frozen=True, slots=True)
class LimitedView:
    alpha_deg: Annotated[float, "the setpoint after the reachable-set, rate and acceleration limits"]
    beta_deg: float
    at_limit: Annotated[bool, "the request was outside the reachable set or the field's tilt limit"]
    rate_limited: bool
    requested_deg: Annotated[tuple[float, float], "the tilt asked for (integrated rate in rate mode), before any limit"]


@quick_init
@dataclass(frozen=True, slots=True)
class FeedforwardView:
    offsets_mm: Annotated[
        tuple[float, float, float],
        "the load feedforward's offsets to the kinematic length targets, as sent (after the stroke clamp)",
    ]
    force_pred_n: Annotated[tuple[float, float, float], "the model's force for each leg (statics + inertia)"]
    gains_source: Annotated[tuple[GainsSource, GainsSource, GainsSource], "where each actuator's loop gains came from"]


@quick_init
@dataclass(frozen=True, slots=True)
class ActuatorView:
    """A leg's newest feedback frame; only ``leg`` and ``heard`` until one was heard."""

    leg: Annotated[int, "0-based leg"]
    heard: Annotated[bool, "a feedback frame has been heard"]
    state: Annotated[FirmwareState | None, "firmware state in the feedback frame"] = None
    flags: Annotated[int | None, "FeedbackFlag bits"] = None
    counter: Annotated[int | None, "the frame's rolling counter"] = None
    length_mm: Annotated[float | None, "measured length"] = None
    force_n: Annotated[float | None, "measured force"] = None


@quick_init
@dataclass(frozen=True, slots=True)
class HeartbeatView:
    leg: Annotated[int, "0-based leg"]
    heard: Annotated[bool, "a heartbeat has been heard"]
    state: Annotated[FirmwareState | None, "firmware state"] = None
    error_flags: Annotated[int | None, "ErrorFlag bits, latched until CLEAR_FAULT"] = None
    rejected_frames: Annotated[int | None, "frames the firmware refused"] = None


@quick_init
@dataclass(frozen=True, slots=True)
class TickCounters:
    ticks: int = 0
    fk_failures: int = 0
    clamped_ticks: int = 0
    leg_step_limited: int = 0
    setpoint_timeouts: int = 0
    stroke_clamped: int = 0


@quick_init
@dataclass(frozen=True, slots=True)
class TickStatus:
    """The status after one tick: the driver's part (the service completes it into ``tvc.io.counts.ServiceStatus``)."""

    state: ServiceState
    faults: Annotated[tuple[Fault, ...], "the faults active this tick"]
    setpoint_fresh: Annotated[bool, "the newest setpoint is younger than the timeout"]
    setpoint_timeout_s: float
    tilt_max_deg: Annotated[float, "the field tilt limit in force"]
    actuators: tuple[ActuatorView, ActuatorView, ActuatorView]
    heartbeats: tuple[HeartbeatView, HeartbeatView, HeartbeatView]
    counters: TickCounters
    setpoint: Annotated[SetpointView | None, "the newest setpoint (fresh or not)"] = None
    limited: Annotated[LimitedView | None, "while active"] = None
    correction_deg: Annotated[tuple[float, float] | None, "PID correction (alpha, beta), while active"] = None
    feedforward: Annotated[FeedforwardView | None, "the load feedforward, while active with control.load_feedforward on"] = None
    estimate: Annotated[EstimateView | None, "FK estimate, when all three lengths are known and FK converged"] = None
    legs_target_mm: Annotated[tuple[float, float, float] | None, "targets sent this tick"] = None
    legs_measured_mm: Annotated[tuple[float, float, float] | None, "when all three were heard"] = None
    forces_n: Annotated[tuple[float, float, float] | None, "when all three were heard"] = None


@dataclass(frozen=True, slots=True)
class LoadsRecord:
    """The thrust and the lateral load at the duct estimated from the legs' forces, and what the model cannot
    explain (tvc.control.fouling; issue 16.3-16.5). Published at the estimator's rate (50 Hz) on ``loads``."""

    estimate_ns: Annotated[int, "the time the estimate is for (the centre of its 0.1 s window), monotonic ns"]
    thrust_n: Annotated[float, "propeller thrust along the axis"]
    thrust_sigma_n: Annotated[float, "its standard deviation (the force fit's residual)"]
    lateral_n: Annotated[
        tuple[float, float], "force at the duct's centre of pressure the duct model does not explain, platform i and j axes"
    ]
    lateral_sigma_n: Annotated[tuple[float, float], "their standard deviations"]
    force_measured_n: Annotated[tuple[float, float, float], "each leg's force, the window's fit"]
    force_predicted_n: Annotated[
        tuple[float, float, float], "each leg's force the model predicts with the estimated thrust and no lateral load"
    ]
    leg_rate_mm_s: Annotated[tuple[float, float, float], "each leg's speed"]
    duct_score: Annotated[float, "the duct-fouling test statistic (chi-square, 2 degrees of freedom) over the detector's window"]
    leg_scores: Annotated[tuple[float, float, float], "each leg's friction test statistic (chi-square, 2 degrees of freedom)"]
    threshold: Annotated[float, "the statistics' alarm level (from the false-alarm probability)"]
    friction_n: Annotated[tuple[float, float, float], "each leg's Coulomb friction beyond the model, as fitted over the window"]
    viscous_nsm: Annotated[tuple[float, float, float], "each leg's viscous friction beyond the model, as fitted over the window"]
    findings: Annotated[tuple[Fault, ...], "the load faults active (duct_fouling, leg_friction)"] = ()
    judged: Annotated[
        bool,
        "false: not tested, the estimate's window held a late interval between samples (a late tick), or more than a "
        "quarter of the detector's window was such estimates",
    ] = True
    left_out: Annotated[int, "estimates left out of the judgment so far for late ticks (since the monitor started)"] = 0


# ---------------------------------------------------------------------- events
@dataclass(frozen=True, slots=True)
class StateChanged:
    event: ClassVar[EventKind] = EventKind.STATE
    state: ServiceState
    previous: ServiceState
    faults: Annotated[tuple[FaultKind, ...], "the faults active at the change"]


@dataclass(frozen=True, slots=True)
class FaultRaised:
    event: ClassVar[EventKind] = EventKind.FAULT
    kind: FaultKind
    leg: Annotated[int | None, "0-based leg; left out for the whole service"]
    detail: str
    action: Annotated[FaultAction, "what the configuration does about it"]
    adapter: Annotated[str | None, "the adapter an adapter fault is about"] = None


@dataclass(frozen=True, slots=True)
class FaultCleared:
    event: ClassVar[EventKind] = EventKind.FAULT_CLEARED
    kind: FaultKind
    leg: Annotated[int | None, "0-based leg; left out for the whole service"]
    adapter: Annotated[str | None, "the adapter an adapter fault is about"] = None


@dataclass(frozen=True, slots=True)
class SetpointEvent:
    event: ClassVar[EventKind] = EventKind.SETPOINT
    kind: SetpointChange
    origin: Annotated[str | None, "where the setpoints come (came) from"] = None
    detail: Annotated[str, "in words"] = ""


@dataclass(frozen=True, slots=True)
class GainsEvent:
    """An actuator's loop gains adopted (read), or the configured ones kept for the actuators that did not answer."""

    event: ClassVar[EventKind] = EventKind.ACTUATOR_GAINS
    source: Annotated[GainsSource, "read from the actuator, or the configured ones kept"]
    leg: Annotated[int | None, "0-based leg; left out when the configured gains are kept"] = None
    kp: Annotated[float | None, "N/m (read)"] = None
    ki: Annotated[float | None, "N/(m·s) (read)"] = None
    kd: Annotated[float | None, "N·s/m (read)"] = None
    unanswered: Annotated[tuple[int, ...], "configured: the 0-based legs whose reads went unanswered"] = ()
    detail: Annotated[str, "in words"] = ""


Event = StateChanged | FaultRaised | FaultCleared | SetpointEvent | GainsEvent
EVENT_TYPES: tuple[type, ...] = (StateChanged, FaultRaised, FaultCleared, SetpointEvent, GainsEvent)


def severity(ev: Event) -> Severity:
    """How loud an event is, in the log and in Foxglove's Log panel: a fault that disables is an error, one
    that holds, a lost setpoint stream and the configured gains kept are warnings, the rest (state changes,
    faults cleared, gains read) information."""
    if isinstance(ev, FaultRaised):
        return Severity.ERROR if ev.action == FaultAction.DISABLE else Severity.WARNING
    if isinstance(ev, SetpointEvent) and ev.kind == SetpointChange.LOST:
        return Severity.WARNING
    if isinstance(ev, GainsEvent) and ev.source == GainsSource.CONFIGURED:
        return Severity.WARNING  # the actuators did not answer: the feedforward runs on the configured gains
    return Severity.INFO
