"""The adapters' supervisor's decisions in virtual time (tvc.service.supervise.Supervisor): exact detection times,
the restart backoff, the latch of the critical adapters."""

from __future__ import annotations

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
