"""The service-state table (tvc.control.modes.TABLE) row by row: each row driven into from a real ControlCore
against the simulator in virtual time, its condition made true, and the rows the tick takes (so each row's next
state), what it sends and its target checked. Then the table's own properties and docs/driver.md."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise

import pytest
from msgspec.structs import replace

from tests.support import ROOT
from tests.support.rig import Rig
from tvc.control.modes import ALWAYS, TABLE, Do, Modes, Row, markdown
from tvc.control.status import ServiceState
from tvc.control.tick import Requests, TickOutput
from tvc.faults import FaultAction, FaultKind
from tvc.protocol.codec import GROUP_NODE, Action, FaultMode, FirmwareState

S = ServiceState
SENT = "sent"  # a target is sent, its value checked by the scenario if at all
ESTOP = ((GROUP_NODE, Action.ESTOP),)
DISABLE = ((GROUP_NODE, Action.DISABLE),)
ENABLE_ALL = ((1, Action.ENABLE), (2, Action.ENABLE), (3, Action.ENABLE))


@dataclass
class Seen:
    """The tick a scenario ends with and what it must show."""

    rig: Rig
    out: TickOutput
    rows: tuple[str, ...]  # the rows the tick takes, "state condition", in order
    controls: tuple[tuple[int, Action], ...] = ()
    target: object = None  # None (nothing sent), SENT, or the exact lengths


def taken(rig: Rig) -> tuple[str, ...]:
    return tuple(f"{r.state.value} {r.when.name}" for r in rig.core.rows_taken)


def ticks(seconds: float, rig: Rig) -> int:
    return round(seconds * 1e9 / rig.period_ns)


def active(**overrides) -> Rig:
    rig = Rig(**overrides).active()
    rig.run(0.3, rig.angle(6.0, 3.0))
    return rig


def bus_error_action(rig: Rig, action: FaultAction) -> None:
    c = rig.core.cfg.control
    rig.core.reconfigure(replace(c, fault_actions=replace(c.fault_actions, bus_error=action)))


def until(rig: Rig, state: ServiceState, seconds: float = 2.0, setpoint=None) -> TickOutput:
    out = rig.run(seconds, setpoint, until=lambda o: o.status.state == state)[-1]
    assert rig.state == state
    return out


# ---------------------------------------------------------------- waiting
def waiting_stop() -> Seen:
    rig = Rig()
    out = rig.tick(requests=Requests(stop=True))
    return Seen(rig, out, ("waiting stop", "stopping legs_off", "stopped otherwise"))


def waiting_estop() -> Seen:
    rig = Rig()
    out = rig.tick(requests=Requests(estop=True))
    return Seen(rig, out, ("waiting estop", "estop otherwise"), ESTOP)


def waiting_unheard() -> Seen:
    rig = Rig()
    rig.sim.inject(3, FaultMode.SILENT)
    rig.tick()
    assert taken(rig) == ("waiting unheard",)  # booting: not heard yet
    outs = rig.run(rig.cfg.control.startup_timeout_s + 0.05)
    assert all(o.status.state == S.WAITING and not o.controls and o.group_target_mm is None for o in outs)
    assert [(f.kind, f.leg) for f in outs[-1].status.faults] == [(FaultKind.SILENT, 2)]  # silent, whose action is hold
    return Seen(rig, outs[-1], ("waiting unheard",))


def waiting_fault_disables() -> Seen:
    rig = Rig(control={"fault_actions": {"bus_error": "disable"}})
    rig.bus_ok = False
    out = rig.run(1.0, until=lambda o: o.status.state != S.WAITING)[-1]
    return Seen(rig, out, ("waiting fault_disables", "disabled fault_disables"), DISABLE)


def waiting_fault_holds() -> Seen:
    rig = Rig()
    rig.bus_ok = False
    out = rig.run(1.0, until=lambda o: o.status.state != S.WAITING)[-1]
    measured = out.status.legs_measured_mm
    assert measured is not None
    return Seen(rig, out, ("waiting fault_holds", "hold fault_holds"), target=measured)  # no targets yet: the measured


def waiting_otherwise() -> Seen:
    rig = Rig()
    out = rig.run(1.0, until=lambda o: o.status.state != S.WAITING)[-1]
    return Seen(rig, out, ("waiting otherwise", "enabling idle"), ENABLE_ALL)


# ---------------------------------------------------------------- enabling
def enabling(**overrides) -> Rig:
    """In enabling, the actuators IDLE: what the driver sends does not reach them."""
    rig = Rig(**overrides)
    rig.drop_tx = True
    until(rig, S.ENABLING)
    return rig


def enabling_stop() -> Seen:
    rig = enabling()
    out = rig.tick(requests=Requests(stop=True))
    return Seen(rig, out, ("enabling stop", "stopping legs_off", "stopped otherwise"))


def enabling_estop() -> Seen:
    rig = enabling()
    out = rig.tick(requests=Requests(estop=True))
    return Seen(rig, out, ("enabling estop", "estop otherwise"), ESTOP)


def enabling_fault_disables() -> Seen:
    rig = enabling(control={"fault_actions": {"bus_error": "disable"}})
    rig.bus_ok = False
    out = rig.tick()
    return Seen(rig, out, ("enabling fault_disables", "disabled fault_disables"), DISABLE)


def enabling_fault_holds() -> Seen:
    rig = enabling()
    rig.bus_ok = False
    out = rig.tick()
    return Seen(rig, out, ("enabling fault_holds", "hold fault_holds"), target=out.status.legs_measured_mm)


def enabling_idle() -> Seen:
    rig = enabling()
    entered_ns = rig.now_ns  # the ENABLE at the entry, lost
    outs = rig.run(2.0, until=lambda o: bool(o.controls))
    assert rig.now_ns - entered_ns == ticks(rig.cfg.control.enable_timeout_s, rig) * rig.period_ns  # retried after 1 s
    assert all(o.status.state == S.ENABLING for o in outs)
    return Seen(rig, outs[-1], ("enabling idle",), ENABLE_ALL)


def enabling_ready() -> Seen:
    rig = Rig()
    until(rig, S.ENABLING)
    out = until(rig, S.ACTIVE)
    measured, sent = out.status.legs_measured_mm, rig.core.kinematic_targets_mm
    assert measured is not None and sent is not None
    assert max(abs(a - b) for a, b in zip(sent, measured)) < 0.5  # restarted from the measured pose
    return Seen(rig, out, ("enabling ready", "active otherwise"), target=SENT)


def estop_clear() -> Seen:
    """The clear takes estop to waiting, waiting to enabling, and enabling waits: the actuators are still in ESTOP."""
    rig = estopped()
    out = rig.tick(rig.angle(6.0, 3.0), Requests(clear=True))
    assert all(fw.state == FirmwareState.ESTOP for fw in rig.sim.nodes) and not rig.core.estop_latched
    return Seen(rig, out, ("estop clear", "waiting otherwise", "enabling otherwise"), ((GROUP_NODE, Action.CLEAR_FAULT),))


# ---------------------------------------------------------------- active
def active_stop() -> Seen:
    rig = active()
    out = rig.tick(None, Requests(stop=True))
    return Seen(rig, out, ("active stop", "stopping neutral_pending"), target=SENT)


def active_estop() -> Seen:
    rig = active()
    out = rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    return Seen(rig, out, ("active estop", "estop otherwise"), ESTOP)


def active_fault_disables() -> Seen:
    rig = active(control={"fault_actions": {"bus_error": "disable"}})
    rig.bus_ok = False
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("active fault_disables", "disabled fault_disables"), DISABLE)


def active_fault_holds() -> Seen:
    rig = active()
    last = rig.core.kinematic_targets_mm
    rig.bus_ok = False
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("active fault_holds", "hold fault_holds"), target=last)  # the last targets


def active_otherwise() -> Seen:
    """Tracking, and the CLEAR_FAULT budget comes back ten fault_retry_s after the last clear."""
    rig = active(control={"fault_retry_s": 0.1, "fault_retries": 1})
    rig.sim.inject(3, FaultMode.SENSOR_SPIKE, 8.0)  # the firmware faults, the driver clears it once
    until(rig, S.DISABLED, 1.0, rig.angle(6.0, 3.0))
    cleared_ns = rig.now_ns
    rig.sim.inject(3, FaultMode.NONE)
    until(rig, S.ACTIVE, 1.0, rig.angle(6.0, 3.0))
    assert rig.core.timers.clears == 1
    outs = rig.run(2.0, rig.angle(6.0, 3.0), until=lambda o: rig.core.timers.clears == 0)
    assert rig.now_ns - cleared_ns == (ticks(10 * 0.1, rig) + 1) * rig.period_ns  # more than 1 s
    assert all(o.status.state == S.ACTIVE for o in outs)
    return Seen(rig, outs[-1], ("active otherwise",), target=SENT)


# ---------------------------------------------------------------- hold
def held() -> Rig:
    rig = active()
    rig.bus_ok = False
    rig.tick(rig.angle(6.0, 3.0))
    assert rig.state == S.HOLD
    return rig


def hold_stop() -> Seen:
    rig = held()
    out = rig.tick(None, Requests(stop=True))
    return Seen(rig, out, ("hold stop", "stopping neutral_pending"), target=SENT)


def hold_estop() -> Seen:
    rig = held()
    out = rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    return Seen(rig, out, ("hold estop", "estop otherwise"), ESTOP)


def hold_fault_disables() -> Seen:
    rig = held()
    bus_error_action(rig, FaultAction.DISABLE)
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("hold fault_disables", "disabled fault_disables"), DISABLE)


def hold_fault_holds() -> Seen:
    rig = held()
    kept = rig.outputs[-1].group_target_mm
    assert kept is not None
    out = rig.run(0.2, rig.angle(-6.0, 3.0))[-1]  # the setpoint moves: the hold does not
    assert all(o.group_target_mm == kept for o in rig.outputs[-ticks(0.2, rig) :])
    return Seen(rig, out, ("hold fault_holds",), target=kept)


def hold_otherwise() -> Seen:
    rig = held()
    rig.bus_ok = True
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("hold otherwise", "enabling ready", "active otherwise"), target=SENT)


# ---------------------------------------------------------------- disabled
def disabled() -> Rig:
    """Disabled by a bus error, the actuators IDLE by now."""
    rig = active(control={"fault_actions": {"bus_error": "disable"}})
    rig.bus_ok = False
    rig.run(0.1, rig.angle(6.0, 3.0))
    assert rig.state == S.DISABLED and all(fw.state == FirmwareState.IDLE for fw in rig.sim.nodes)
    return rig


def disabled_stop() -> Seen:
    rig = disabled()
    out = rig.tick(None, Requests(stop=True))
    return Seen(rig, out, ("disabled stop", "stopping legs_off", "stopped otherwise"))


def disabled_estop() -> Seen:
    rig = disabled()
    out = rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    return Seen(rig, out, ("disabled estop", "estop otherwise"), ESTOP)


def disabled_fault_disables() -> Seen:
    """A firmware fault that no CLEAR_FAULT reaches: DISABLE every 0.5 s, CLEAR_FAULT every fault_retry_s, at
    most fault_retries times (the first at the entry)."""
    rig = active(control={"fault_retry_s": 0.5, "fault_retries": 3})
    rig.sim.inject(3, FaultMode.SENSOR_SPIKE, 8.0)  # beyond the firmware's 5 mm check: it faults
    rig.drop_tx = True
    entry = until(rig, S.DISABLED, 1.0, rig.angle(6.0, 3.0))
    clear = ((3, Action.CLEAR_FAULT),)
    assert entry.controls == DISABLE + clear
    half = ticks(0.5, rig)
    outs = [rig.tick(rig.angle(6.0, 3.0)) for _ in range(4 * half)]
    sent = {i: o.controls for i, o in enumerate(outs, 1) if o.controls}
    assert sent == {half: DISABLE + clear, 2 * half: DISABLE + clear, 3 * half: DISABLE, 4 * half: DISABLE}
    assert all(o.status.state == S.DISABLED for o in outs)
    return Seen(rig, outs[-1], ("disabled fault_disables",), DISABLE)


def disabled_fault_holds() -> Seen:
    rig = disabled()
    last = rig.core.kinematic_targets_mm
    bus_error_action(rig, FaultAction.HOLD)
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("disabled fault_holds", "hold fault_holds"), target=last)


def disabled_otherwise() -> Seen:
    rig = disabled()
    rig.run(1.0, rig.angle(6.0, 3.0))  # the last ENABLE (entering enabling) enable_timeout_s ago: the next is due
    rig.bus_ok = True
    out = rig.tick(rig.angle(6.0, 3.0))
    return Seen(rig, out, ("disabled otherwise", "enabling idle"), ENABLE_ALL)


# ---------------------------------------------------------------- estop
def estopped() -> Rig:
    rig = active()
    rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    rig.run(0.3, rig.angle(6.0, 3.0))
    assert rig.state == S.ESTOP and all(fw.state == FirmwareState.ESTOP for fw in rig.sim.nodes)
    return rig


def estop_stop() -> Seen:
    rig = estopped()
    out = rig.tick(None, Requests(stop=True))
    return Seen(rig, out, ("estop stop", "stopping legs_off", "stopped otherwise"))


def estop_otherwise() -> Seen:
    rig = estopped()
    outs = rig.run(0.5, rig.angle(6.0, 3.0))
    sent = [i for i, o in enumerate(outs) if o.controls]
    assert [b - a for a, b in pairwise(sent)] == [ticks(0.1, rig)] * 4  # ESTOP every 100 ms
    out = rig.run(0.2, rig.angle(6.0, 3.0), until=lambda o: bool(o.controls))[-1]
    return Seen(rig, out, ("estop otherwise",), ESTOP)


# ---------------------------------------------------------------- stopping
def stopping(drop_tx: bool = False) -> Rig:
    """Stopping from 12° (``drop_tx``: nothing the driver sends reaches the actuators after the stop)."""
    rig = Rig().active()
    rig.run(1.0, rig.angle(12.0, 0.0))
    rig.tick(None, Requests(stop=True))
    rig.drop_tx = drop_tx
    return rig


def stopping_neutral_pending() -> Seen:
    rig = stopping()
    before = math.hypot(rig.core.limiter.alpha, rig.core.limiter.beta)
    out = rig.tick()
    assert 0.0 < math.hypot(rig.core.limiter.alpha, rig.core.limiter.beta) < before  # on its way to neutral
    return Seen(rig, out, ("stopping neutral_pending",), target=SENT)


def stopping_legs_off() -> Seen:
    """The actuators never answer: stopped exactly stop_timeout_s after the request."""
    rig = stopping(drop_tx=True)
    stop_ns = rig.now_ns
    out = until(rig, S.STOPPED, 4.0)
    assert rig.now_ns - stop_ns == ticks(rig.cfg.control.stop_timeout_s, rig) * rig.period_ns
    assert all(fw.state in (FirmwareState.ENABLED, FirmwareState.HOLDING) for fw in rig.sim.nodes)  # never off
    return Seen(rig, out, ("stopping legs_off", "stopped otherwise"))


def stopping_otherwise() -> Seen:
    """Past 0.6 stop_timeout_s, the actuators still ENABLED: DISABLE every 100 ms."""
    rig = stopping(drop_tx=True)
    outs = rig.run(0.6 * rig.cfg.control.stop_timeout_s + 0.5)
    sent = [i for i, o in enumerate(outs) if o.controls]
    assert len(sent) >= 4 and [b - a for a, b in pairwise(sent)] == [ticks(0.1, rig)] * (len(sent) - 1)
    assert all(outs[i].controls == DISABLE for i in sent)
    out = rig.run(0.2, until=lambda o: bool(o.controls))[-1]
    return Seen(rig, out, ("stopping otherwise",), DISABLE)


# ---------------------------------------------------------------- stopped
def stopped_otherwise() -> Seen:
    """Stopped stays stopped and sends nothing, an e-stop request or a clear included."""
    rig = Rig()
    rig.tick(requests=Requests(stop=True))
    assert rig.state == S.STOPPED
    rig.tick(requests=Requests(estop=True))
    out = rig.tick(requests=Requests(clear=True))
    return Seen(rig, out, ("stopped otherwise",))


SCENARIOS: dict[tuple[ServiceState, str], Callable[[], Seen]] = {
    (S.WAITING, "stop"): waiting_stop,
    (S.WAITING, "estop"): waiting_estop,
    (S.WAITING, "unheard"): waiting_unheard,
    (S.WAITING, "fault_disables"): waiting_fault_disables,
    (S.WAITING, "fault_holds"): waiting_fault_holds,
    (S.WAITING, "otherwise"): waiting_otherwise,
    (S.ENABLING, "stop"): enabling_stop,
    (S.ENABLING, "estop"): enabling_estop,
    (S.ENABLING, "fault_disables"): enabling_fault_disables,
    (S.ENABLING, "fault_holds"): enabling_fault_holds,
    (S.ENABLING, "idle"): enabling_idle,
    (S.ENABLING, "ready"): enabling_ready,
    (S.ENABLING, "otherwise"): estop_clear,
    (S.ACTIVE, "stop"): active_stop,
    (S.ACTIVE, "estop"): active_estop,
    (S.ACTIVE, "fault_disables"): active_fault_disables,
    (S.ACTIVE, "fault_holds"): active_fault_holds,
    (S.ACTIVE, "otherwise"): active_otherwise,
    (S.HOLD, "stop"): hold_stop,
    (S.HOLD, "estop"): hold_estop,
    (S.HOLD, "fault_disables"): hold_fault_disables,
    (S.HOLD, "fault_holds"): hold_fault_holds,
    (S.HOLD, "otherwise"): hold_otherwise,
    (S.DISABLED, "stop"): disabled_stop,
    (S.DISABLED, "estop"): disabled_estop,
    (S.DISABLED, "fault_disables"): disabled_fault_disables,
    (S.DISABLED, "fault_holds"): disabled_fault_holds,
    (S.DISABLED, "otherwise"): disabled_otherwise,
    (S.ESTOP, "stop"): estop_stop,
    (S.ESTOP, "clear"): estop_clear,
    (S.ESTOP, "otherwise"): estop_otherwise,
    (S.STOPPING, "neutral_pending"): stopping_neutral_pending,
    (S.STOPPING, "legs_off"): stopping_legs_off,
    (S.STOPPING, "otherwise"): stopping_otherwise,
    (S.STOPPED, "otherwise"): stopped_otherwise,
}


@pytest.mark.parametrize("row", TABLE, ids=lambda r: f"{r.state.value}-{r.when.name}")
def test_each_row_from_a_real_core(row: Row):
    seen = SCENARIOS[row.state, row.when.name]()
    rows = taken(seen.rig)
    assert rows == seen.rows
    assert seen.rig.core.state == seen.out.status.state
    k = rows.index(f"{row.state.value} {row.when.name}")  # the row is taken ...
    after = seen.rig.core.rows_taken[k + 1].state if k + 1 < len(rows) else seen.rig.core.state
    assert after == row.next  # ... into its next state
    assert seen.out.controls == seen.controls
    if seen.target is None:
        assert seen.out.group_target_mm is None
    elif seen.target == SENT:
        assert seen.out.group_target_mm is not None
    else:
        assert seen.out.group_target_mm == pytest.approx(seen.target, abs=1e-9)


def test_every_row_has_its_scenario():
    assert sorted(SCENARIOS, key=str) == sorted(((r.state, r.when.name) for r in TABLE), key=str)


def test_every_state_has_rows_ending_in_otherwise():
    for state in ServiceState:
        rows = [r for r in TABLE if r.state == state]
        assert rows, state
        assert [r.when for r in rows].index(ALWAYS) == len(rows) - 1, state  # exhaustive, and no row after it is dead
        assert len({r.when.name for r in rows}) == len(rows), state


def test_every_state_and_every_row_is_reachable_from_waiting():
    seen, todo = {S.WAITING}, [S.WAITING]
    while todo:
        state = todo.pop()
        for r in TABLE:
            if r.state == state and r.next not in seen:
                seen.add(r.next)
                todo.append(r.next)
    assert seen == set(ServiceState)


def test_an_unknown_state_is_an_error_not_a_default():
    rig = Rig()
    rig.tick()
    rig.core.state = "bogus"  # type: ignore[assignment]
    with pytest.raises(LookupError, match="no rows"):
        rig.tick()
    actions = rig.core._actions()
    partial = Modes(actions, tuple(r for r in TABLE if r.state != S.HOLD))
    with pytest.raises(LookupError, match="hold"):
        partial.step(S.HOLD, object())  # type: ignore[arg-type]


def test_the_table_binds_every_action_and_never_loops_within_a_tick():
    with pytest.raises(ValueError, match="TRACK"):
        Modes({d: (lambda f: None) for d in Do if d != Do.TRACK})
    loop = (Row(S.WAITING, ALWAYS, S.ENABLING), Row(S.ENABLING, ALWAYS, S.WAITING))
    with pytest.raises(RuntimeError, match="does not settle"):
        Modes({d: (lambda f: None) for d in Do}, loop).step(S.WAITING, object())  # type: ignore[arg-type]


def test_the_state_table_in_docs_driver_md_is_rendered_from_the_table():
    text = (ROOT / "docs" / "driver.md").read_text()
    assert markdown() in text, "run `python -m tvc.tools.driver_doc docs/driver.md`"
    assert "| state | does | next |" not in text and len(markdown().splitlines()) == len(TABLE) + 6  # one line a row
