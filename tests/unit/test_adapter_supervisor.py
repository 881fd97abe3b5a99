"""The adapters' supervisor's decisions in virtual time (tvc.service.supervise.Supervisor): exact detection times,
the restart backoff, the latch of the critical adapters."""

from __future__ import annotations

import math

import pytest

from tvc.config import AdaptersConfig
from tvc.faults import FaultKind
from tvc.io.worker import WorkerHealth
from tvc.service.supervise import Supervisor

pytestmark = pytest.mark.parallel

S = 1_000_000_000
CFG = AdaptersConfig(wedge_timeout_s=3.0, restart=True, restart_backoff_s=1.0, restart_backoff_max_s=8.0)


def ok(name: str, progress_ns: int) -> WorkerHealth:
    return WorkerHealth(name, True, None, progress_ns, 0)


def dead(name: str, progress_ns: int, error: str = "RuntimeError: boom") -> WorkerHealth:
    return WorkerHealth(name, False, error, progress_ns, 1)


def test_a_wedge_is_found_at_the_first_assessment_past_the_bound_and_not_before() -> None:
    sup = Supervisor(CFG)
    # progress stops at t = 1 s; assessed every 0.1 s
    found = None
    for k in range(0, 60):
        now = k * S // 10
        a = sup.assess(now, [ok("zenoh", min(now, 1 * S))])
        if a.faults:
            found = now
            break
    assert found == 41 * S // 10  # 3.0 s after the last progress is not yet wedged (> bound), 3.1 s is
    (f,) = a.faults
    assert (f.kind, f.adapter, f.leg) == (FaultKind.ADAPTER_WEDGED, "zenoh", None)
    assert f.detail == "zenoh: no progress for 3.1 s"
    assert a.verdicts[0].restart_in_s == 1.0 and not a.critical_lost


def test_a_dead_thread_is_found_at_once_with_its_error() -> None:
    sup = Supervisor(CFG)
    assert sup.assess(0, [ok("mcap", 0)]).faults == ()
    a = sup.assess(S // 10, [dead("mcap", 0)])
    (f,) = a.faults
    assert (f.kind, f.adapter, f.detail) == (FaultKind.ADAPTER_DEAD, "mcap", "mcap: RuntimeError: boom")


def test_restarts_back_off_doubling_to_the_cap_and_a_sound_stretch_forgives() -> None:
    sup = Supervisor(CFG)
    t = 0
    delays = []
    for _ in range(6):
        a = sup.assess(t, [dead("foxglove", t)])
        assert a.verdicts and a.verdicts[0].fault is not None
        delay = a.verdicts[0].restart_in_s
        assert delay is not None
        delays.append(delay)
        due = t + round(delay * S)
        assert sup.assess(due - 1, [dead("foxglove", t)]).restart == ()  # not a nanosecond early
        assert sup.assess(due, [dead("foxglove", t)]).restart == ("foxglove",)
        sup.restarted("foxglove", due)
        t = due + S // 10
    assert delays == [1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
    # the new instance is sound: the fault clears at its first assessment
    a = sup.assess(t, [ok("foxglove", t)])
    assert a.faults == () and a.verdicts[0].fault is None
    # sound for the cap (8 s): forgiven, the next failure waits the first delay again
    sup.assess(t + 8 * S, [ok("foxglove", t + 8 * S)])
    a = sup.assess(t + 8 * S + 1, [dead("foxglove", t + 8 * S)])
    assert a.verdicts[0].restart_in_s == 1.0
    assert sup.counts().adapters[0].restarts == 6


def test_a_restarted_adapter_that_fails_again_is_a_new_failure() -> None:
    sup = Supervisor(CFG)
    sup.assess(0, [dead("script", 0)])
    assert sup.assess(S, [dead("script", 0)]).restart == ("script",)
    sup.restarted("script", S)
    a = sup.assess(S + S // 10, [dead("script", S, "ValueError: again")])
    assert a.verdicts[0].restart_in_s == 2.0
    assert a.faults[0].detail == "script: ValueError: again"


def test_a_critical_adapter_latches_and_is_never_restarted() -> None:
    sup = Supervisor(CFG)
    a = sup.assess(5 * S, [ok("mavlink", 1 * S), ok("can", 5 * S)])
    assert a.critical_lost and a.faults[0].adapter == "mavlink" and a.faults[0].kind == FaultKind.ADAPTER_WEDGED
    assert a.verdicts[0].restart_in_s is None
    for k in range(1, 100):  # progress resumes: still latched, no restart
        a = sup.assess(5 * S + k * S, [ok("mavlink", 5 * S + k * S), ok("can", 5 * S + k * S)])
        assert a.critical_lost and len(a.faults) == 1 and a.restart == () and a.verdicts == ()
    assert sup.counts().critical_lost
    assert [v.state for v in sup.counts().adapters] == ["wedged", "ok"]


def test_without_restart_a_wedged_adapter_clears_when_it_moves_again() -> None:
    sup = Supervisor(AdaptersConfig(wedge_timeout_s=1.0, restart=False))
    a = sup.assess(2 * S, [ok("zenoh", 0)])
    assert a.faults and a.verdicts[0].restart_in_s is None
    assert sup.assess(10 * S, [ok("zenoh", 0)]).restart == ()
    a = sup.assess(11 * S, [ok("zenoh", 11 * S)])
    assert a.faults == () and a.verdicts[0].fault is None


# ---------------------------------------------------------------------- the driver's part, in virtual time
def _held_at(rig, alpha_deg: float, beta_deg: float, seconds: float) -> None:
    rig.run(seconds, setpoint=lambda t: rig.angle(alpha_deg, beta_deg))


def _tilt_deg(out) -> float:
    est = out.status.estimate
    return math.hypot(est.alpha_deg, est.beta_deg)


def test_a_critical_adapter_lost_takes_the_thruster_to_neutral_smoothly_and_another_only_reports() -> None:
    from tests.support.rig import Rig
    from tvc.control.status import Fault, FaultCleared, FaultRaised, ServiceState
    from tvc.faults import FaultAction

    rig = Rig().active()
    _held_at(rig, 10.0, 0.0, 1.5)
    assert _tilt_deg(rig.outputs[-1]) == pytest.approx(10.0, abs=0.2)
    rig.adapter_faults = (Fault(FaultKind.ADAPTER_DEAD, None, "mcap: RuntimeError: x", "mcap"),)
    outs = rig.run(0.5, setpoint=lambda t: rig.angle(10.0, 0.0))
    (raised,) = [e for o in outs for e in o.events if isinstance(e, FaultRaised)]
    assert (raised.kind, raised.adapter, raised.action) == (FaultKind.ADAPTER_DEAD, "mcap", FaultAction.REPORT)
    assert rig.state == ServiceState.ACTIVE and _tilt_deg(outs[-1]) == pytest.approx(10.0, abs=0.2)  # reported only
    rig.adapter_faults = (Fault(FaultKind.ADAPTER_WEDGED, None, "mavlink: no progress for 3.1 s", "mavlink"),)
    t0 = rig.now_ns
    outs = rig.run(1.0, setpoint=lambda t: rig.angle(10.0, 0.0))
    events = [e for o in outs for e in o.events]
    raised = [e for e in events if isinstance(e, FaultRaised)]
    assert [(e.kind, e.adapter, e.action) for e in raised] == [(FaultKind.ADAPTER_WEDGED, "mavlink", FaultAction.NEUTRAL)]
    assert [(e.kind, e.adapter) for e in events if isinstance(e, FaultCleared)] == [(FaultKind.ADAPTER_DEAD, "mcap")]
    # neutral along the limiter's path (60°/s, 300°/s²) while the setpoint still asks 10°: its target at 0 after
    # 0.37 s (74 ticks), the measured tilt under 0.5° after 0.30 s (deterministic, asserted to the tick)
    first = next(i for i, o in enumerate(outs) if o.status.limited and abs(o.status.limited.alpha_deg) < 1e-6)
    below = next(i for i, o in enumerate(outs) if _tilt_deg(o) < 0.5)
    assert (first + 1, below + 1) == (74, 60)
    assert all(o.status.state == ServiceState.ACTIVE for o in outs) and rig.core.setpoint_fresh
    assert _tilt_deg(outs[-1]) < 0.3 and rig.now_ns - t0 == S


def test_a_critical_adapter_lost_with_the_action_disable_disables() -> None:
    from tests.support.rig import Rig
    from tvc.control.status import Fault, ServiceState

    rig = Rig(control={"fault_actions": {"adapter_dead": "disable"}}).active()
    rig.adapter_faults = (Fault(FaultKind.ADAPTER_DEAD, None, "can: RuntimeError: x", "can"),)
    rig.run(0.05)
    assert rig.state == ServiceState.DISABLED


def test_neutral_is_offered_for_the_adapter_faults_only() -> None:
    from tvc.config import load_config
    from tvc.errors import ConfigError

    assert load_config(overrides={"control": {"fault_actions": {"adapter_wedged": "hold"}}})
    with pytest.raises(ConfigError, match=r"control.fault_actions.silent.*'hold', 'disable'"):
        load_config(overrides={"control": {"fault_actions": {"silent": "neutral"}}})
    with pytest.raises(ConfigError, match=r"control.fault_actions.adapter_dead"):
        load_config(overrides={"control": {"fault_actions": {"adapter_dead": "report"}}})
    with pytest.raises(ConfigError, match=r"adapters.restart_backoff_max_s"):
        load_config(overrides={"adapters": {"restart_backoff_s": 5.0, "restart_backoff_max_s": 1.0}})
    with pytest.raises(ConfigError, match=r"adapters.wedge_timeout_s.*0.5"):
        load_config(overrides={"adapters": {"wedge_timeout_s": 0.4}})


def test_a_stall_of_the_whole_process_is_not_a_wedge_but_a_wedge_after_it_is() -> None:
    sup = Supervisor(CFG, stall_s=0.5)
    for k in range(11):  # polls every 0.1 s, progress until 1 s
        assert sup.assess(k * S // 10, [ok("mavlink", k * S // 10)]).faults == ()
    # the process stalls for 5 s (the host starved it): the first poll after it finds no progress since 1 s
    assert sup.assess(6 * S, [ok("mavlink", 1 * S)]).faults == () and sup.stalls == 1
    a = sup.assess(6 * S + S // 10, [ok("mavlink", 6 * S + S // 20)])  # it moves again
    assert a.faults == ()
    # a real wedge after the stall: found the bound after its last progress, as ever
    t = 6 * S + S // 10
    found = None
    while found is None:
        t += S // 10
        if sup.assess(t, [ok("mavlink", 6 * S + S // 20)]).faults:
            found = t
    assert found == 91 * S // 10  # 9.1 s: the first poll more than 3 s after its last progress at 6.05 s
    # and a stall while it is wedged already does not hide it (latched: critical)
    assert sup.assess(20 * S, [ok("mavlink", 6 * S)]).critical_lost


def test_a_wedged_adapter_is_logged_with_where_each_thread_waits() -> None:
    """The log line of a wedge names the function the stuck thread is blocked in (``stacks``, by thread name)."""
    import io
    import json
    import threading

    from tvc.io.log import EventLog
    from tvc.service.supervise import Slot, SupervisorThread

    release = threading.Event()

    def blocked_in_a_write() -> None:
        release.wait(10)

    stuck = threading.Thread(target=blocked_in_a_write, name="mcap", daemon=True)
    stuck.start()

    class Stuck:
        def health(self) -> WorkerHealth:
            return ok("mcap", 0)

    out = io.StringIO()
    now = [0]
    sup = SupervisorThread(CFG, EventLog("tvc", out), clock_ns=lambda: now[0])
    sup.add(Slot("mcap", Stuck()))
    try:
        for k in range(41):  # polled every 0.1 s (a longer gap would be a stall of the whole process)
            now[0] = k * S // 10
            faults = sup.poll().faults
        assert [f.kind for f in faults] == [FaultKind.ADAPTER_WEDGED]
    finally:
        release.set()
        stuck.join(2)
    (line,) = [json.loads(x) for x in out.getvalue().splitlines() if '"adapter_wedged"' in x]
    assert line["adapter"] == "mcap" and line["detail"] == "mcap: no progress for 3.1 s"
    frames = line["stacks"]["mcap"]  # innermost last: Event.wait, its Condition.wait, then the adapter's own
    assert frames[-1].endswith(" wait") and any(f.endswith(" blocked_in_a_write") for f in frames[-4:]), frames
