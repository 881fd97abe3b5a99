"""``leg_tracking``: a leg that does not follow its target (tvc.control.supervisor), in virtual time.

The firmware's own jam check needs its force saturated for 0.2 s. A jammed leg whose target keeps moving both
ways (a sine) can stay below that for ever; the driver sees the leg stay far from its target.
"""

import itertools
import math

import pytest

from tests.support.loads import demo, fly
from tests.support.response import duct_rig
from tests.support.rig import Rig
from tvc.config import load_config
from tvc.control.status import Fault, FaultRaised, ServiceState
from tvc.control.supervisor import Health, LegFeedback, LegHeartbeat
from tvc.errors import ConfigError
from tvc.faults import FaultAction, FaultKind
from tvc.io.mavlink.attitude_out import FAIL_MOTOR, FAULT_FLAGS
from tvc.io.mavlink.statustext import text_for
from tvc.protocol.codec import ErrorFlag, FaultMode, FeedbackFlag, FirmwareState


def sine(rig):
    return lambda t: rig.angle(14.0 * math.sin(t), 0.0)


def raised(outs, kind):
    return [(k, e) for k, o in enumerate(outs) for e in o.events if isinstance(e, FaultRaised) and e.kind == kind]


def jammed(leg, feedforward, **control):
    """Leg ``leg`` jammed at neutral, then a 14° α sine until the driver finds it (at most 4 s)."""
    rig = Rig(control={"load_feedforward": feedforward, **control}).active()
    rig.run(1.0, rig.angle(0.0, 0.0))
    rig.sim.inject(leg, FaultMode.JAM)
    outs = rig.run(4.0, sine(rig), until=lambda o: any(f.kind == FaultKind.LEG_TRACKING for f in o.status.faults))
    return rig, outs


@pytest.mark.parametrize("leg", [2, 3])
@pytest.mark.parametrize("feedforward", [True, False], ids=["feedforward", "no feedforward"])
def test_a_leg_jammed_in_a_sine_is_found_though_its_firmware_does_not_fault(leg, feedforward, capsys):
    """Legs 2 and 3 move half as far as leg 1 in an α sine: jammed, their force does not saturate, so their firmware
    does not fault (before this fault kind a 10 s sine went unreported). The driver finds it and holds; freed
    then, the leg reaches its held target, the fault clears and the service goes on."""
    rig, outs = jammed(leg, feedforward)
    found = raised(outs, FaultKind.LEG_TRACKING)
    assert found, "not found in 4 s"
    k, event = found[0]
    with capsys.disabled():
        print(
            f"\n[report] leg {leg} jammed in a 14° α sine ({'with' if feedforward else 'without'} the feedforward): "
            f"leg_tracking after {(k + 1) / 200:.2f} s ({event.detail})"
        )
    assert event.leg == leg - 1 and event.action == FaultAction.HOLD
    assert (k + 1) / 200 <= 2.0
    assert not raised(outs, FaultKind.ACTUATOR_FAULT)  # the firmware's own check had not caught it
    assert outs[k].status.state == ServiceState.HOLD
    # over MAVLink: MOTOR_ERROR while it lasts, and a STATUSTEXT warning within the 50 characters
    text = text_for(Fault(event.kind, event.leg, event.detail))
    assert FAULT_FLAGS[FaultKind.LEG_TRACKING] == FAIL_MOTOR
    assert text == f"TVC not following: {event.detail}" and len(text) <= 50
    rig.sim.inject(leg, FaultMode.NONE)
    after = rig.run(2.0, sine(rig))
    assert after[-1].status.state == ServiceState.ACTIVE
    assert not any(f.kind == FaultKind.LEG_TRACKING for f in after[-1].status.faults)


def test_a_leg_still_jammed_while_held_is_then_disabled_by_its_firmware():
    """Held, the jammed leg's error stops changing sign: its force saturates and the firmware's jam fault follows
    (no CLEAR_FAULT retries here, so it stays disabled)."""
    rig, outs = jammed(2, True, fault_retries=0)
    assert outs[-1].status.state == ServiceState.HOLD
    after = rig.run(3.0, sine(rig))
    assert [e.leg for _, e in raised(after, FaultKind.ACTUATOR_FAULT)] == [1]
    assert after[-1].status.state == ServiceState.DISABLED


@pytest.mark.parametrize("feedforward", [True, False], ids=["feedforward", "no feedforward"])
def test_no_leg_tracking_fault_in_the_demo_with_duct_loads(feedforward, capsys):
    """The demo script twice (circle, steps to the reach's edge, link loss, return) with duct loads at 2.5 m/s, no
    fault. With the feedforward no leg comes near the 8 mm; without it, a leg lags its target (which moves at the
    leg speed limit) by up to 13.5 mm in the diagonal step, for up to 0.37 s: less than the fault's 0.5 s."""
    rig = duct_rig(control={"load_feedforward": feedforward}).active()
    outs = fly(rig, 2 * 26.0, demo(rig, rig.now_ns))
    assert not raised(outs, FaultKind.LEG_TRACKING)
    c = rig.cfg.control
    worst, run, longest = 0.0, [0, 0, 0], 0
    for prev, o in itertools.pairwise(outs):  # the target sent last tick against this tick's reading
        s, f = o.status, prev.status.feedforward
        if s.state != ServiceState.ACTIVE or not prev.status.legs_target_mm or not s.legs_measured_mm:
            continue
        for i, (t, m) in enumerate(zip(prev.status.legs_target_mm, s.legs_measured_mm)):
            error = abs(t - (f.offsets_mm[i] if f else 0.0) - m)  # from the kinematic target (offsets are forces)
            worst = max(worst, error)
            run[i] = run[i] + 1 if error > c.tracking_error_mm else 0
            longest = max(longest, run[i])
    with capsys.disabled():
        print(
            f"\n[report] demo x2 {'with' if feedforward else 'without'} the feedforward: largest leg error {worst:.2f} mm, "
            f"longest above {c.tracking_error_mm:g} mm {longest / c.rate_hz:.3f} s (the fault: {c.tracking_time_s:g} s)"
        )
    if feedforward:
        assert worst < 0.75 * c.tracking_error_mm
    else:  # behind by more than the 8 mm, but for less than a window (the progress rule is the test above's)
        assert worst > c.tracking_error_mm and longest / c.rate_hz < c.tracking_time_s


@pytest.mark.parametrize("speed_mm_s, found", [(0.0, True), (1.0, True), (4.0, False), (10.0, False)])
def test_a_leg_far_from_its_target_is_faulted_only_if_it_does_not_move(speed_mm_s, found):
    """The supervisor alone, fed 20 ms frames whose readings flicker by one resolution step: leg 1's target 22 mm
    away for 1 s while the leg moves towards it at ``speed_mm_s``. Moving less than 1 mm in 0.5 s (0-1 mm/s) it
    is leg_tracking from 0.5 s on, and stays so while it is that far (creeping on does not clear it); moving
    faster, never, though it stays more than 8 mm behind for the whole second."""
    cfg = load_config()
    health = Health(cfg.control, cfg.limits)
    nodes = cfg.can.node_ids
    kinds = []
    for k in range(51):
        t = k * 20_000_000
        flicker = 0.001 * (k % 2)
        L = 308.0 + speed_mm_s * t / 1e9 + flicker
        fb = tuple(
            LegFeedback(n, x, 0.0, 0.0, FirmwareState.ENABLED, FeedbackFlag(0), k, stamp_ns=t)
            for n, x in zip(nodes, (L, 320.0 + flicker, 320.0 + flicker))
        )
        hb = tuple(LegHeartbeat(n, FirmwareState.ENABLED, ErrorFlag(0), 0, 1, stamp_ns=t) for n in nodes)
        targets = (330.0, 320.0, 320.0)
        kinds.append({(f.kind, f.leg) for f in health.assess(t, fb, hb, targets, tracked_mm=targets)})
    tracking = [k for k, ks in enumerate(kinds) if (FaultKind.LEG_TRACKING, 0) in ks]
    if found:
        assert tracking == list(range(25, 51))  # from 0.5 s on, to the end
    else:
        assert not tracking
        assert 330.0 - (308.0 + speed_mm_s * 1.0) > cfg.control.tracking_error_mm  # behind all along
    assert all(ks <= {(FaultKind.LEG_TRACKING, 0)} for ks in kinds)  # nothing else


def test_the_tracking_limits_are_checked():
    with pytest.raises(ConfigError, match=r"control\.tracking_error_mm"):
        load_config(overrides={"control": {"tracking_error_mm": 0.1}})
    with pytest.raises(ConfigError, match=r"control\.fault_actions\.leg_tracking: 'report' is not one of"):
        load_config(overrides={"control": {"fault_actions": {"leg_tracking": "report"}}})
    assert load_config().control.fault_actions.leg_tracking == FaultAction.HOLD


def test_a_jam_is_found_through_the_actuator_watchdog_s_trips_of_a_stalling_driver():
    """A driver that stalls for 40 ms every 0.1 s trips the actuator's 25 ms command watchdog each time: the jammed
    leg reports HOLDING between the stalls' ends and the next target. It is still driven and still jammed, and
    found (a check that took only ENABLED restarted its window at every trip: a starved CI guest never found it)."""
    rig = Rig(control={"actuator_watchdog_ms": 25}).active()
    rig.run(1.0, rig.angle(0.0, 0.0))
    rig.sim.inject(2, FaultMode.JAM)
    go, outs, holding = sine(rig), [], 0
    start_ns = rig.now_ns
    while (t := (rig.now_ns - start_ns) / 1e9) < 4.0 and not raised(outs, FaultKind.LEG_TRACKING):
        outs.append(out := rig.tick(go(t), periods=8 if len(outs) % 12 == 11 else 1))
        holding += any(h is not None and h.state == FirmwareState.HOLDING for h in out.status.heartbeats)
    assert holding > 0  # the watchdog did trip
    found = raised(outs, FaultKind.LEG_TRACKING)
    assert found and found[0][1].leg == 1, "not found in 4 s"
