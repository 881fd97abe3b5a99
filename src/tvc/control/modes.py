"""The service states as a table: each state's rows, in order, each a condition, the next state and the actions.

``ControlCore.tick`` takes the first row of the current state whose condition holds, runs its actions and
enters its next state. Entering another state takes that state's rows in the same tick (a clear re-enables at
once, a stop turns toward neutral at once); a row that keeps the state ends the tick. Every state's last row
holds always, so each tick ends in a state; a state without rows is an error, not a silent default (compare
ArduPilot's ``AP_Mount_Backend::update_mnt_target()``, one exhaustive switch ending in ``INTERNAL_ERROR``).

The conditions are pure predicates over a tick's ``Facts``; the actions are named here and done by
``ControlCore``. docs/driver.md's state table is rendered from this one (``markdown``), and a test checks it.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from tvc.control.status import ServiceState
from tvc.faults import FaultAction
from tvc.protocol.codec import FirmwareState


class Facts(Protocol):
    """What the conditions read in a tick."""

    @property
    def stop_requested(self) -> bool: ...
    @property
    def clear_requested(self) -> bool: ...
    @property
    def estop_latched(self) -> bool: ...
    @property
    def heard(self) -> bool:
        """Feedback and a heartbeat from all three actuators."""

    @property
    def silent(self) -> bool:
        """A silent fault is active."""

    @property
    def fault_action(self) -> FaultAction | None:
        """What the active faults ask: disable wins over hold; a fault only reported does not act."""

    @property
    def legs(self) -> tuple[FirmwareState | None, FirmwareState | None, FirmwareState | None]:
        """Each actuator's state in its newest feedback (None: none yet)."""

    @property
    def pose_known(self) -> bool: ...
    @property
    def stop_timed_out(self) -> bool:
        """``stop_timeout_s`` has passed since the stop request."""

    @property
    def neutral_pending(self) -> bool:
        """This tick's step toward neutral (taken while all are ENABLED or HOLDING, the pose is known and less than
        0.6 ``stop_timeout_s`` has passed) has not reached it."""


@dataclass(frozen=True)
class When:
    """A row's condition: a named predicate with its text for the documentation."""

    name: str
    text: str
    holds: Callable[[Facts], bool]


# an enum member's lookup through its class costs a third of a microsecond: the predicates read these
_DISABLE, _HOLD, _IDLE = FaultAction.DISABLE, FaultAction.HOLD, FirmwareState.IDLE
_ON = (FirmwareState.ENABLED, FirmwareState.HOLDING)
_OFF = (FirmwareState.IDLE, FirmwareState.FAULT, FirmwareState.ESTOP, None)

STOP = When("stop", "a stop request (SIGTERM, SIGINT, `--duration-s`)", lambda f: f.stop_requested)
ESTOP = When("estop", "e-stop latched: a request, or an actuator reports ESTOP", lambda f: f.estop_latched)
CLEAR = When("clear", "a clear request", lambda f: f.clear_requested)
UNHEARD = When(
    "unheard",
    "an actuator not heard yet (booting), or silent (unheard `startup_timeout_s`, 2 s, after the start)",
    lambda f: not f.heard or f.silent,
)
FAULT_DISABLES = When(
    "fault_disables", "an active fault whose action is disable", lambda f: f.fault_action is FaultAction.DISABLE
)
FAULT_HOLDS = When(
    "fault_holds", "an active fault whose action is hold, none disable", lambda f: f.fault_action is FaultAction.HOLD
)
IDLE = When("idle", "an actuator IDLE", lambda f: _IDLE in f.legs)
READY = When("ready", "all ENABLED or HOLDING, the pose known", lambda f: f.pose_known and all(s in _ON for s in f.legs))
NEUTRAL_PENDING = When(
    "neutral_pending",
    "all ENABLED or HOLDING, the pose known, less than 0.6 `stop_timeout_s` passed: this tick's step toward neutral "
    "(taken) does not reach it (0.2°)",
    lambda f: f.neutral_pending,
)
LEGS_OFF = When(
    "legs_off",
    "all IDLE, FAULT, ESTOP or unheard, or `stop_timeout_s` (3 s) passed",
    lambda f: f.stop_timed_out or all(s in _OFF for s in f.legs),
)
ALWAYS = When("otherwise", "otherwise", lambda f: True)


class Do(enum.Enum):
    """A row's actions, done by ``ControlCore`` (the value is the text for the documentation)."""

    START_STOP = "the stop timer starts"
    CLEAR = "CLEAR_FAULT to all; the e-stop unlatched"
    REPEAT_ESTOP = "ESTOP to all every 100 ms"
    DISABLE = "DISABLE to all (brakes)"
    REPEAT_DISABLE = "DISABLE to all every 0.5 s"
    FORGET_HOLD = "the hold lengths forgotten"
    RETRY_CLEAR = "CLEAR_FAULT to each actuator in firmware fault every `fault_retry_s` (2 s), at most `fault_retries` (3) times"
    PICK_HOLD = "the hold lengths: the last targets, else the measured lengths if inside the stroke"
    HOLD = "the hold lengths sent (the firmware watchdog stays quiet)"
    ENABLE = "ENABLE to each IDLE actuator every `enable_timeout_s` (1 s)"
    RESTORE_CLEARS = "the CLEAR_FAULT budget restored after ten `fault_retry_s` without a clear"
    RESTART = "the limiter, the PID and the feedforward restarted from the measured pose"
    TRACK = "the setpoint tracked (neutral, or hold, when older than `setpoint_timeout_s`)"
    NEUTRAL = "the step toward neutral sent"
    REPEAT_DISABLE_STOP = "DISABLE to all every 100 ms"


@dataclass(frozen=True)
class Row:
    """In ``state``, when the condition holds: do the actions, in order, and go to ``next``."""

    state: ServiceState
    when: When
    next: ServiceState
    does: tuple[Do, ...] = ()


S = ServiceState
# fmt: off
TABLE: tuple[Row, ...] = (
    Row(S.WAITING, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.WAITING, ESTOP, S.ESTOP),
    Row(S.WAITING, UNHEARD, S.WAITING),
    Row(S.WAITING, FAULT_DISABLES, S.DISABLED, (Do.DISABLE,)),
    Row(S.WAITING, FAULT_HOLDS, S.HOLD, (Do.PICK_HOLD,)),
    Row(S.WAITING, ALWAYS, S.ENABLING),

    Row(S.ENABLING, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.ENABLING, ESTOP, S.ESTOP),
    Row(S.ENABLING, FAULT_DISABLES, S.DISABLED, (Do.DISABLE,)),
    Row(S.ENABLING, FAULT_HOLDS, S.HOLD, (Do.PICK_HOLD,)),
    Row(S.ENABLING, IDLE, S.ENABLING, (Do.RESTORE_CLEARS, Do.ENABLE)),
    Row(S.ENABLING, READY, S.ACTIVE, (Do.RESTART,)),
    Row(S.ENABLING, ALWAYS, S.ENABLING, (Do.RESTORE_CLEARS,)),

    Row(S.ACTIVE, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.ACTIVE, ESTOP, S.ESTOP),
    Row(S.ACTIVE, FAULT_DISABLES, S.DISABLED, (Do.DISABLE,)),
    Row(S.ACTIVE, FAULT_HOLDS, S.HOLD, (Do.PICK_HOLD,)),
    Row(S.ACTIVE, ALWAYS, S.ACTIVE, (Do.RESTORE_CLEARS, Do.TRACK)),

    Row(S.HOLD, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.HOLD, ESTOP, S.ESTOP),
    Row(S.HOLD, FAULT_DISABLES, S.DISABLED, (Do.DISABLE,)),
    Row(S.HOLD, FAULT_HOLDS, S.HOLD, (Do.HOLD,)),
    Row(S.HOLD, ALWAYS, S.ENABLING),

    Row(S.DISABLED, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.DISABLED, ESTOP, S.ESTOP),
    Row(S.DISABLED, FAULT_DISABLES, S.DISABLED, (Do.REPEAT_DISABLE, Do.FORGET_HOLD, Do.RETRY_CLEAR)),
    Row(S.DISABLED, FAULT_HOLDS, S.HOLD, (Do.PICK_HOLD,)),
    Row(S.DISABLED, ALWAYS, S.ENABLING),

    Row(S.ESTOP, STOP, S.STOPPING, (Do.START_STOP,)),
    Row(S.ESTOP, CLEAR, S.WAITING, (Do.CLEAR,)),
    Row(S.ESTOP, ALWAYS, S.ESTOP, (Do.REPEAT_ESTOP,)),

    Row(S.STOPPING, NEUTRAL_PENDING, S.STOPPING, (Do.NEUTRAL,)),
    Row(S.STOPPING, LEGS_OFF, S.STOPPED),
    Row(S.STOPPING, ALWAYS, S.STOPPING, (Do.REPEAT_DISABLE_STOP,)),

    Row(S.STOPPED, ALWAYS, S.STOPPED),
)
# fmt: on

_C = TypeVar("_C", bound=Facts)
_STATES = len(ServiceState)  # a tick passes through each state at most once


@dataclass(frozen=True, slots=True)
class _Bound(Generic[_C]):
    row: Row
    holds: Callable[[Facts], bool]
    next: ServiceState
    actions: tuple[Callable[[_C], None], ...]


class Modes(Generic[_C]):
    """The table bound to the actions' implementations: ``step`` is one tick's transitions."""

    def __init__(self, actions: Mapping[Do, Callable[[_C], None]], table: tuple[Row, ...] = TABLE) -> None:
        missing = [d.name for d in Do if d not in actions]
        if missing:
            raise ValueError(f"actions without an implementation: {', '.join(missing)}")
        # keyed by the state's name: an enum member hashes in Python (Enum.__hash__), its name's hash is cached
        self.rows: dict[str, tuple[_Bound[_C], ...]] = {}
        for r in table:
            bound = _Bound(r, r.when.holds, r.next, tuple(actions[d] for d in r.does))
            self.rows[r.state._name_] = (*self.rows.get(r.state._name_, ()), bound)

    def step(self, state: ServiceState, facts: _C) -> tuple[ServiceState, tuple[Row, ...]]:
        """The state this tick ends in and the rows taken on the way (their actions done, in order)."""
        taken: list[Row] = []
        for _ in range(_STATES):
            try:
                rows = self.rows[state._name_]
            except (AttributeError, KeyError):  # not a ServiceState, or one the table lacks
                raise LookupError(f"the service state {state!r} has no rows") from None
            for b in rows:
                if b.holds(facts):
                    break
            else:
                raise LookupError(f"no row of {state.value} holds")
            taken.append(b.row)
            for act in b.actions:
                act(facts)
            if b.next is state:
                return state, tuple(taken)
            state = b.next
        raise RuntimeError("the service state does not settle in a tick: " + " → ".join(r.next.value for r in taken))


def markdown(table: tuple[Row, ...] = TABLE) -> str:
    """The state table of docs/driver.md: one line a row, in the order the tick takes them."""
    lines = [BEGIN, "", "| state | when | next | does |", "|---|---|---|---|"]
    last: ServiceState | None = None
    for r in table:
        state = r.state.value if r.state is not last else ""
        nxt = f"{r.next.value}" + (" (stays)" if r.next is r.state else "")
        does = "; ".join(d.value for d in r.does) or "—"
        lines.append(f"| {state} | {r.when.text} | {nxt} | {does} |")
        last = r.state
    return "\n".join([*lines, "", END])


BEGIN = "<!-- generated from tvc.control.modes.TABLE by `python -m tvc.tools.driver_doc docs/driver.md`: do not edit -->"
END = "<!-- end of the generated state table -->"
