"""The fault matrix (docs/faults.md) in virtual time: each fault injected into the simulator through the Rig, as the
vcan scenario suite injects it (the same node, mode, value and motion), and its detection latency asserted against
its own bound, with the fault kind, the leg, the action, the state, the MAVLink failure flag and the recovery.

Deterministic: the same figures every run on any host. ``LATENCY_S`` is the matrix's bound for each fault;
``EXPECTED_S`` what the detection rule gives here (a tick or two of slack), which a regression breaks first.
The vcan suite (tests/vcan/test_scenarios_vcan.py) checks over the real kernel CAN that each fault is found
at all, within generous wall-time bounds.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field

import can
import pytest

from tests.support.flight import Flight, Motion, circle, hold, yaw_sine
from tvc.control.status import FaultCleared, FaultRaised, ServiceState
from tvc.faults import FaultAction, FaultKind
from tvc.io.can_adapter import ActuatorBus
from tvc.io.log import EventLog
from tvc.io.mavlink.attitude_out import FAIL_COMMS, FAIL_ENCODER, FAIL_MOTOR, FAULT_FLAGS
from tvc.protocol.codec import FaultMode, FirmwareState


@dataclass(frozen=True)
class Case:
    name: str
    node: int
    mode: FaultMode
    value: float
    kind: FaultKind
    state: ServiceState  # the documented state
    flag: int  # the MAVLink failure flag
    bound_s: float  # the fault matrix's bound
    expected_s: float  # what the detection rule gives here: a regression passes this first
    motion: Motion = field(default=hold(5.0, 5.0))  # before the injection
    after: Motion | None = None  # from the injection on (a jammed leg must be asked to move)
    recovers: bool = True  # once the fault is cleared in the simulator, the service is active again
    recover_s: float = 5.0
    held_first: FaultKind | None = None  # raised (and held for) before the fault itself


# the vcan scenario suite's cases (its [control] fault_retries = 20: a jam re-faults while it lasts)
CASES = [
    Case("actuator 2 silent", 2, FaultMode.SILENT, 0.0, FaultKind.SILENT, ServiceState.HOLD, FAIL_COMMS, 1.0, 0.12),
    # a 10 ms burst every 0.5 s: found at the first burst that a 10 ms feedback frame falls into
    Case(
        "sensor 3 spikes 4.5 mm",
        3,
        FaultMode.SENSOR_SPIKE,
        4.5,
        FaultKind.SENSOR_JUMP,
        ServiceState.HOLD,
        FAIL_ENCODER,
        1.5,
        0.55,
    ),
    Case("actuator 3 reboots", 3, FaultMode.REBOOT, 0.0, FaultKind.SILENT, ServiceState.HOLD, FAIL_COMMS, 1.0, 0.12),
    # asked to move, its firmware faults at the force limit; leg_tracking holds first
    Case(
        "actuator 1 jammed",
        1,
        FaultMode.JAM,
        0.0,
        FaultKind.ACTUATOR_FAULT,
        ServiceState.DISABLED,
        FAIL_MOTOR,
        10.0,
        3.0,
        after=hold(0.0, 10.0),
        held_first=FaultKind.LEG_TRACKING,
        recover_s=30.0,
    ),
    # its firmware does not fault (the error changes sign): the driver's leg_tracking finds it and holds
    Case(
        "actuator 2 jammed in a sine",
        2,
        FaultMode.JAM,
        0.0,
        FaultKind.LEG_TRACKING,
        ServiceState.HOLD,
        FAIL_MOTOR,
        3.0,
        0.8,
        motion=hold(0.0, 0.0),
        after=yaw_sine(14.0),
        recover_s=30.0,
    ),
    # disabled (brakes on) where the firmware had servoed its leg on the frozen reading; once it reads again the
    # fault clears and the service enables: the leg braked inside the stroke
    Case(
        "sensor 1 stuck",
        1,
        FaultMode.SENSOR_STUCK,
        0.0,
        FaultKind.SENSOR_STUCK,
        ServiceState.DISABLED,
        FAIL_ENCODER,
        2.5,
        0.35,
        motion=circle(8.0),
    ),
    # undetectable until the real leg, servoed on the drifting reading, meets its end stop: braked beyond the
    # stroke, it stays disabled until someone looks at it
    Case(
        "sensor 2 drifts 40 mm/s",
        2,
        FaultMode.SENSOR_DRIFT,
        40.0,
        FaultKind.OUT_OF_STROKE,
        ServiceState.DISABLED,
        FAIL_ENCODER,
        2.5,
        1.2,
        recovers=False,
    ),
]


@dataclass(frozen=True)
class Latency:
    event_s: float | None  # the FaultRaised event
    state_s: float | None  # the documented state
    flag_s: float | None  # the failure flag in the status the MAVLink attitude report reads
    raised: FaultRaised | None

    def __str__(self) -> str:
        def s(x: float | None) -> str:
            return "never" if x is None else f"{x:.3f} s"

        what = f"{self.raised.kind.value} ({self.raised.action.value}: {self.raised.detail})" if self.raised else "nothing"
        return f"{what}: event {s(self.event_s)}, state {s(self.state_s)}, flag {s(self.flag_s)}"


def latency(outs: list, period_s: float, kind: FaultKind, leg: int | None, state: ServiceState, flag: int) -> Latency:
    """Seconds from the injection (before the first of ``outs``) to the tick that shows each."""
    event = state_at = flag_at = None
    raised = None
    for k, o in enumerate(outs):
        t = (k + 1) * period_s
        if event is None:
            raised = next((e for e in o.events if isinstance(e, FaultRaised) and e.kind == kind and e.leg == leg), None)
            event = t if raised is not None else None
        if state_at is None and o.status.state == state:
            state_at = t
        if flag_at is None and any(FAULT_FLAGS[f.kind] & flag for f in o.status.faults):
            flag_at = t
    return Latency(event, state_at, flag_at, raised)


def report(capsys, text: str) -> None:
    with capsys.disabled():
        print(f"\n[report] {text}")


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_each_fault_is_found_within_its_bound_and_acted_on(case: Case, capsys):
    f = Flight()
    f.fly(1.0, case.motion)
    assert f.rig.state == ServiceState.ACTIVE
    f.rig.sim.inject(case.node, case.mode, case.value)
    leg = case.node - 1
    outs = f.fly(
        case.bound_s + 0.5,
        case.after or case.motion,
        until=lambda o: o.status.state == case.state and any(e.kind == case.kind for e in o.status.faults),
    )
    lat = latency(outs, f.rig.period_ns / 1e9, case.kind, leg, case.state, case.flag)
    report(capsys, f"fault latency in virtual time, {case.name}: {lat} (bound {case.bound_s} s, expected {case.expected_s} s)")
    assert lat.raised is not None, f"{case.kind} on leg {leg} not raised in {case.bound_s + 0.5} s: {outs[-1].status.faults}"
    assert lat.event_s is not None and lat.event_s <= min(case.bound_s, case.expected_s), lat
    assert lat.state_s is not None and lat.state_s <= min(case.bound_s, case.expected_s), lat
    assert lat.flag_s is not None and lat.flag_s <= lat.event_s, lat  # in the status from the fault's own tick
    if case.held_first is not None:
        first = latency(outs, f.rig.period_ns / 1e9, case.held_first, leg, ServiceState.HOLD, case.flag)
        assert first.event_s is not None and first.event_s < lat.event_s and first.state_s is not None, first
        report(capsys, f"  first {case.held_first.value} after {first.event_s:.3f} s, held")
    want = FaultAction.DISABLE if case.state == ServiceState.DISABLED else FaultAction.HOLD
    assert lat.raised.action == want
    back = []
    if case.state == ServiceState.HOLD:  # the last targets, kept while it holds (a reboot's is over in 0.2 s)
        held = outs[-1].group_target_mm
        back = f.fly(0.2, case.after or case.motion, until=lambda o: o.status.state != ServiceState.HOLD)
        assert held is not None and all(o.group_target_mm == held for o in back if o.status.state == ServiceState.HOLD)
    f.rig.sim.inject(case.node, FaultMode.NONE)
    back += f.fly(case.recover_s, hold(5.0, 5.0), until=lambda o: o.status.state == ServiceState.ACTIVE)
    if case.recovers:
        assert back[-1].status.state == ServiceState.ACTIVE, [x.kind for x in back[-1].status.faults]
        assert FaultCleared(case.kind, leg) in [e for o in back for e in o.events]
        k = next(i for i, o in enumerate(back) if o.status.state == ServiceState.ACTIVE)
        measured, ff = back[k].status.legs_measured_mm, back[k].status.feedforward
        kinematic = [t - (ff.offsets_mm[i] if ff else 0.0) for i, t in enumerate(back[k].group_target_mm)]
        assert max(abs(a - b) for a, b in zip(kinematic, measured)) < 1.0  # from the measured position
    else:  # braked at its end stop: disabled until a person looks at it
        assert back[-1].status.state == ServiceState.DISABLED and case.kind in {f.kind for f in back[-1].status.faults}
        assert all(fw.state in (FirmwareState.IDLE, FirmwareState.FAULT) for fw in f.rig.sim.nodes)


def test_the_same_fault_gives_the_same_latency_every_run():
    """Virtual time: a figure is the design's, not the host's."""

    def silent_s() -> float:
        f = Flight()
        f.fly(1.0, hold(5.0, 5.0))
        f.rig.sim.inject(2, FaultMode.SILENT)
        outs = f.fly(1.0, hold(5.0, 5.0))
        lat = latency(outs, f.rig.period_ns / 1e9, FaultKind.SILENT, 1, ServiceState.HOLD, FAIL_COMMS)
        assert lat.event_s is not None
        return lat.event_s

    assert silent_s() == silent_s()


class _Interface(can.BusABC):
    """A bus whose interface can be taken down: sends then fail at once, as SocketCAN's with ENETDOWN."""

    def __init__(self) -> None:
        self.up = True
        super().__init__(channel="vcan0")

    def send(self, msg, timeout=None) -> None:
        if not self.up:
            raise can.CanOperationError("send failed: Network is down", 100)

    def _recv_internal(self, timeout):
        return None, False


def test_the_interface_down_holds_within_1_s_and_the_service_comes_back_when_it_is_up(capsys):
    """``ip link set vcan0 down`` for 2 s: no frame in or out; the adapter's sends fail (its ``bus_ok`` turns false
    after 100 ms of them), the actuators go silent. Hold (bus_error) within the matrix's 1 s, active again once up."""
    f = Flight()
    f.fly(1.0, hold(6.0, 3.0))
    iface = _Interface()
    adapter = ActuatorBus(lambda: iface, EventLog("test", io.StringIO()))
    advance = f.rig.sim.advance
    period_ns = f.rig.period_ns

    def tick(motion: Motion):
        f.rig.bus_ok = adapter.bus_ok(f.rig.now_ns + period_ns)
        out = f.tick(motion)
        adapter.send([(0x7E0, bytes(8))] if out.group_target_mm is not None else [], f.rig.now_ns)
        return out

    iface.up, f.rig.drop_tx = False, True
    f.rig.sim.advance = lambda now_ns: (advance(now_ns), [])[1]  # the plant runs on, nothing reaches the driver
    outs = [tick(hold(6.0, 3.0)) for _ in range(round(2.0 / (period_ns / 1e9)))]
    lat = latency(outs, period_ns / 1e9, FaultKind.BUS_ERROR, None, ServiceState.HOLD, FAIL_COMMS)
    iface.up, f.rig.drop_tx = True, False
    f.rig.sim.advance = advance
    back = []
    for _ in range(400):
        back.append(tick(hold(6.0, 3.0)))
        if back[-1].status.state == ServiceState.ACTIVE:
            break
    up_s = len(back) * period_ns / 1e9
    report(capsys, f"fault latency in virtual time, the interface down: {lat}; active {up_s:.3f} s after up")
    assert lat.raised is not None and lat.raised.action == FaultAction.HOLD
    assert lat.event_s is not None and lat.event_s <= 0.12  # the adapter's 100 ms of failed sends, then the tick
    assert lat.state_s is not None and lat.state_s <= 0.12 and lat.flag_s is not None and lat.flag_s <= lat.event_s
    assert outs[-1].status.state == ServiceState.HOLD  # while it is down
    assert back[-1].status.state == ServiceState.ACTIVE and up_s <= 0.5
    assert adapter.send_errors > 0
    rest = f.fly(2.0, hold(6.0, 3.0))
    est = rest[-1].status.estimate
    pitch, yaw = f.map.attitude_for(math.radians(est.alpha_deg), math.radians(est.beta_deg))
    assert math.degrees(pitch) == pytest.approx(6.0, abs=0.2) and math.degrees(yaw) == pytest.approx(3.0, abs=0.2)
