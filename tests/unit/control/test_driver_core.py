"""The driver's control and supervisor logic against the simulator, in virtual time."""

import math

import numpy as np
import pytest

from tests.support.rig import Rig
from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle
from tvc.control.status import FaultCleared, FaultRaised, ServiceState, SetpointChange, SetpointEvent
from tvc.control.tick import Requests
from tvc.faults import FaultKind
from tvc.mechanism.kinematics import limit_violations
from tvc.protocol.codec import Action, FaultMode, FirmwareState


def tilt_errors_deg(outs, after_s=0.0):
    errs = []
    for o in outs:
        s = o.status
        if s.state == ServiceState.ACTIVE and s.limited and s.estimate:
            errs.append(math.hypot(s.estimate.alpha_deg - s.limited.alpha_deg, s.estimate.beta_deg - s.limited.beta_deg))
    return np.array(errs)


def circle(scale=1.0):
    def sp(t):
        a, b = paper_circle(t)
        return Setpoint(SetpointMode.ANGLE, 0, "test", a * scale, b * scale)

    return sp


def assert_targets_safe(rig, outs):
    """Targets inside the stroke; while tracking, the kinematic targets never step (the leg speed limit) and the
    load feedforward's offsets (forces in the firmware's units) stay within their bound and step bound."""
    lim, c = rig.cfg.limits, rig.cfg.control
    step = c.leg_speed_max_mm_s / c.rate_hz + 1e-9
    prev = prev_offsets = None
    for o in outs:
        t = o.group_target_mm
        ff = o.status.feedforward
        offsets = ff.offsets_mm if ff else (0.0, 0.0, 0.0)
        if t is not None:
            assert all(lim.stroke_min_mm <= x <= lim.stroke_max_mm for x in t), t
            assert max(abs(x) for x in offsets) <= c.feedforward_offset_max_mm + 1e-9
            t = tuple(x - d for x, d in zip(t, offsets))
        if t is not None and prev is not None and o.status.state == ServiceState.ACTIVE:
            assert max(abs(a - b) for a, b in zip(t, prev)) <= step  # while tracking, never a step
            assert max(abs(a - b) for a, b in zip(offsets, prev_offsets)) <= c.feedforward_step_max_mm + 1e-9
        prev, prev_offsets = (t, offsets) if o.status.state == ServiceState.ACTIVE else (None, None)


def test_starts_waits_enables_and_tracks_the_circle_within_limits():
    rig = Rig().active()
    outs = rig.run(8.0, circle())
    errs = tilt_errors_deg(outs[400:])
    assert errs.size > 1000
    assert np.sqrt(np.mean(errs**2)) < 0.6 and errs.max() < 1.5  # the largest errors follow the set's corners
    assert_targets_safe(rig, outs)
    legs = np.array([o.status.legs_measured_mm for o in outs])
    assert legs.min() >= rig.cfg.limits.stroke_min_mm - 0.5 and legs.max() <= rig.cfg.limits.stroke_max_mm + 0.5
    assert any(o.status.limited.at_limit for o in outs)  # the 20° circle is clamped in places


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_holds_higher_rates(rate_hz):
    rig = Rig(rate_hz=rate_hz).active()
    outs = rig.run(3.0, circle(0.5))
    errs = tilt_errors_deg(outs[len(outs) // 3 :])
    assert np.sqrt(np.mean(errs**2)) < 0.5


def tracking_rms(kp, ki, load_feedforward=False):
    rig = Rig(
        control={"kp": kp, "ki": ki, "load_feedforward": load_feedforward},
        environment={"flow_speed_ms": 2.5},
        actuator={"buoyancy_mode": "displacement"},
    ).active()
    outs = rig.run(9.0, circle(0.7))
    errs = tilt_errors_deg(outs[1000:])
    return float(np.sqrt(np.mean(errs**2))), float(errs.max())


def test_closed_loop_tracks_better_than_feedforward_under_duct_and_buoyancy(capsys):
    ff_rms, ff_max = tracking_rms(0.0, 0.0)
    cl_rms, cl_max = tracking_rms(3.0, 20.0)
    with capsys.disabled():
        print(
            f"\n[report] 14° circle, duct at 2.5 m/s, displacement buoyancy: feedforward RMS {ff_rms:.3f}° "
            f"max {ff_max:.3f}°; closed loop RMS {cl_rms:.3f}° max {cl_max:.3f}°"
        )
    assert cl_rms < 0.25 * ff_rms
    assert cl_max < 0.5 * ff_max


def test_step_response_does_not_overshoot_much():
    rig = Rig().active()
    rig.run(1.0, rig.angle(0, 0))
    outs = rig.run(4.0, rig.angle(10.0, 0.0))
    alpha = np.array([o.status.estimate.alpha_deg for o in outs])
    assert alpha.max() < 11.5  # without the load feedforward: about 1.3° over (the goals: test_load_feedforward)
    assert abs(alpha[-1] - 10.0) < 0.1
    t_90 = np.argmax(alpha > 9.0) * rig.period_ns / 1e9
    assert t_90 < 0.8  # 60°/s rate limit: 10° takes about 0.2 s plus the acceleration


def test_setpoint_timeout_goes_to_neutral_smoothly_and_resumes_from_where_it_is():
    rig = Rig().active()
    rig.run(2.0, rig.angle(12.0, 5.0))
    outs = rig.run(3.0, None)  # no setpoint: after 1 s neutral
    before = [o for o in outs if o.status.setpoint_fresh]
    assert len(before) == pytest.approx(200, abs=2)
    est = [o.status.estimate for o in outs]
    assert math.hypot(est[-1].alpha_deg, est[-1].beta_deg) < 0.3
    lim = np.array([[o.status.limited.alpha_deg, o.status.limited.beta_deg] for o in outs])
    rates = np.abs(np.diff(lim, axis=0)) * rig.cfg.control.rate_hz
    assert rates.max() <= rig.cfg.control.tilt_rate_max_deg_s + 1e-6
    assert rig.core.counters.setpoint_timeouts == 1
    outs = rig.run(0.05, rig.angle(-10.0, 0.0))
    assert abs(outs[0].status.limited.alpha_deg) < 1.0  # resumes from where it is: no jump


def test_neutral_and_rate_setpoints():
    rig = Rig().active()
    rig.run(1.5, rig.angle(8.0, 0.0))
    rate = Setpoint(SetpointMode.RATE, 0, "test", 0.0, 0.0, 0.0, math.radians(10.0))
    outs = rig.run(1.0, rate)
    assert outs[-1].status.limited.beta_deg == pytest.approx(10.0, abs=0.3)
    assert outs[-1].status.limited.alpha_deg == pytest.approx(8.0, abs=0.05)
    assert not any(o.status.limited.at_limit for o in outs)
    outs = rig.run(2.0, Setpoint(SetpointMode.RATE, 0, "test", 0.0, 0.0, math.radians(20.0), 0.0))  # α into the boundary
    last = outs[-1].status.limited
    a, b = math.radians(last.alpha_deg), math.radians(last.beta_deg)
    assert last.at_limit and last.requested_deg[0] > last.alpha_deg  # the cut is reported
    assert last.beta_deg == pytest.approx(10.0, abs=0.3)  # the axis not commanded stays
    assert rig.core.ws.margin(a, b) >= 0.0 and rig.core.ws.clamp(a * 1.01, b * 1.01).clamped  # on the boundary
    outs = rig.run(1.5, Setpoint(SetpointMode.NEUTRAL, 0, "test"))
    assert math.hypot(outs[-1].status.limited.alpha_deg, outs[-1].status.limited.beta_deg) < 1e-6


def test_the_setpoint_stream_received_lost_and_resumed_are_events():
    rig = Rig().active()
    timeout_s = rig.cfg.control.setpoint_timeout_s

    def setpoint_events(outs):
        return [
            (round(k * rig.period_ns / 1e9, 3), e.kind)
            for k, o in enumerate(outs)
            for e in o.events
            if isinstance(e, SetpointEvent)
        ]

    assert setpoint_events(rig.run(1.0, rig.angle(5.0, 0.0))) == [(0.0, SetpointChange.RECEIVED)]
    outs = rig.run(timeout_s + 0.5)  # the autopilot goes quiet
    assert [k for _, k in setpoint_events(outs)] == [SetpointChange.LOST]
    assert setpoint_events(outs)[0][0] == pytest.approx(timeout_s, abs=2 * rig.period_ns / 1e9)
    assert setpoint_events(rig.run(0.5, rig.angle(5.0, 0.0))) == [(0.0, SetpointChange.RESUMED)]
    assert rig.core.counters.setpoint_timeouts == 1


def test_out_of_workspace_setpoints_are_clamped_and_reported(kin):
    rig = Rig().active()
    outs = rig.run(2.0, rig.angle(30.0, -30.0))
    last = outs[-1].status
    assert last.limited.at_limit
    a, b = math.radians(last.limited.alpha_deg), math.radians(last.limited.beta_deg)
    assert not limit_violations(kin, rig.cfg.limits, kin.inverse(a, b))
    assert last.limited.alpha_deg == pytest.approx(-last.limited.beta_deg, abs=1e-6)  # along its own direction
    assert_targets_safe(rig, outs)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e6])
def test_bad_setpoints_are_rejected_and_never_move_the_thruster(bad):
    rigs = [Rig().active(), Rig().active()]
    for rig in rigs:
        rig.run(1.0, rig.angle(5.0, 0.0))
    for _ in range(50):
        assert not rigs[0].mailbox.put(Setpoint(SetpointMode.ANGLE, rigs[0].now_ns, "test", bad, 0.0))
        for rig in rigs:
            rig.tick()
    assert rigs[0].outputs[-50:] == rigs[1].outputs[-50:]  # the same ticks as a twin that got nothing bad
    assert rigs[0].mailbox.counts().rejected["test_invalid"] == 50


def fault_rig(**overrides):
    rig = Rig(**overrides).active()
    rig.run(1.0, rig.angle(6.0, 3.0))
    return rig


def first(outs, pred):
    for k, o in enumerate(outs):
        if pred(o):
            return k
    return None


def test_an_actuator_unheard_at_start_is_booting_until_the_startup_timeout_then_silent():
    rig = Rig()
    rig.sim.inject(3, FaultMode.SILENT)
    grace_s = rig.cfg.control.startup_timeout_s
    outs = rig.run(grace_s - 0.05)
    events = [e for o in outs for e in o.events]
    assert not [e for e in events if isinstance(e, FaultRaised)]  # booting actuators are not faults
    assert rig.state == ServiceState.WAITING and all(o.group_target_mm is None and not o.controls for o in outs)
    outs = rig.run(0.1)
    faults = [e for o in outs for e in o.events if isinstance(e, FaultRaised)]
    assert [(e.kind, e.leg) for e in faults] == [(FaultKind.SILENT, 2)] and "not heard within 2 s" in faults[0].detail
    assert rig.state == ServiceState.WAITING
    rig.sim.inject(3, FaultMode.NONE)
    outs = rig.run(1.0, until=lambda o: o.status.state == ServiceState.ACTIVE)
    assert rig.state == ServiceState.ACTIVE
    assert FaultCleared(FaultKind.SILENT, 2) in [e for o in outs for e in o.events]


def test_silent_actuator_holds_then_recovers_from_the_measured_position():
    rig = fault_rig()
    rig.sim.inject(2, FaultMode.SILENT)
    outs = rig.run(1.0, rig.angle(-6.0, 0.0))
    k = first(outs, lambda o: o.status.state == ServiceState.HOLD)
    assert k is not None and k * rig.period_ns / 1e9 <= rig.cfg.control.feedback_timeout_s + 0.03
    held = outs[-1].group_target_mm
    assert all(o.group_target_mm == held for o in outs[k + 1 :])
    assert any(f.kind == FaultKind.SILENT and f.leg == 1 for f in outs[-1].status.faults)
    rig.sim.inject(2, FaultMode.NONE)
    outs = rig.run(2.0, rig.angle(-6.0, 0.0))
    k = first(outs, lambda o: o.status.state == ServiceState.ACTIVE)
    assert k is not None
    measured = outs[k].status.legs_measured_mm
    ff = outs[k].status.feedforward  # the load feedforward's offsets, when it is on (the force of the first acceleration)
    if ff is None:
        assert max(abs(a - b) for a, b in zip(outs[k].group_target_mm, measured)) < 1.0  # from measured, not stale
    else:
        kinematic = [t - d for t, d in zip(outs[k].group_target_mm, ff.offsets_mm)]
        assert max(abs(a - b) for a, b in zip(kinematic, measured)) < 1.0  # from measured, not stale
    assert_targets_safe(rig, outs)


def test_jammed_actuator_disables_and_clear_fault_is_retried_a_bounded_number_of_times():
    # the subject is the retry budget; the scenario relies on the firmware's jam detection (its force limit) within
    # each 0.5 s retry, which the load feedforward's offsets delay in this sine (docs/model-in-the-loop.md, limits)
    rig = fault_rig(control={"fault_retry_s": 0.5, "fault_retries": 2, "load_feedforward": False})
    rig.sim.inject(1, FaultMode.JAM)
    outs = rig.run(12.0, lambda t: rig.angle(14.0 * math.sin(t), 0.0))
    k = first(outs, lambda o: o.status.state == ServiceState.DISABLED)
    assert k is not None
    clears = [o for o in outs if any(a == Action.CLEAR_FAULT for _, a in o.controls)]
    assert len(clears) == 2
    assert rig.core.state == ServiceState.DISABLED
    assert all(fw.state in (FirmwareState.IDLE, FirmwareState.FAULT) for fw in rig.sim.nodes)


def test_sensor_spike_holds_and_recovers():
    rig = fault_rig(control={"fault_actions": {"actuator_fault": "hold"}})
    rig.sim.inject(3, FaultMode.SENSOR_SPIKE, 4.0)  # below the firmware's own 5 mm check
    outs = rig.run(1.2, rig.angle(6.0, 3.0))
    assert any(any(f.kind == FaultKind.SENSOR_JUMP for f in o.status.faults) for o in outs)
    assert any(o.status.state == ServiceState.HOLD for o in outs)
    rig.sim.inject(3, FaultMode.NONE)
    outs = rig.run(2.0, rig.angle(6.0, 3.0))
    assert outs[-1].status.state == ServiceState.ACTIVE


def test_stuck_sensor_is_detected_and_disables():
    rig = fault_rig()
    rig.sim.inject(1, FaultMode.SENSOR_STUCK)
    outs = rig.run(2.0, lambda t: rig.angle(12.0 * math.sin(3 * t), 0.0))
    k = first(outs, lambda o: any(f.kind == FaultKind.SENSOR_STUCK for f in o.status.faults))
    assert k is not None
    assert rig.core.state == ServiceState.DISABLED


def test_length_outside_the_stroke_disables():
    rig = fault_rig()
    rig.sim.inject(2, FaultMode.SENSOR_DRIFT, 40.0)  # the reading runs away at 40 mm/s
    outs = rig.run(1.5, rig.angle(6.0, 3.0))
    assert any(any(f.kind == FaultKind.OUT_OF_STROKE for f in o.status.faults) for o in outs)
    assert rig.core.state == ServiceState.DISABLED


def test_bus_error_holds_and_recovers():
    rig = fault_rig()
    rig.bus_ok = False
    outs = rig.run(0.2, rig.angle(-5.0, 0.0))
    assert outs[-1].status.state == ServiceState.HOLD
    rig.bus_ok = True
    outs = rig.run(1.0, rig.angle(-5.0, 0.0))
    assert outs[-1].status.state == ServiceState.ACTIVE


def test_fk_failure_is_a_fault_not_a_crash():
    from tvc.control.supervisor import LegFeedback, LegHeartbeat
    from tvc.control.tick import TickInput
    from tvc.protocol.codec import ErrorFlag, FeedbackFlag

    rig = fault_rig(control={"fault_actions": {"out_of_stroke": "hold"}})
    t = rig.now_ns + rig.period_ns
    fb = tuple(
        LegFeedback(n, L, 0.0, 0.0, FirmwareState.ENABLED, FeedbackFlag(0), 0, stamp_ns=t)
        for n, L in zip(rig.cfg.can.node_ids, (100.0, 500.0, 300.0))
    )
    hb = tuple(LegHeartbeat(n, FirmwareState.ENABLED, ErrorFlag(0), 0, 1, stamp_ns=t) for n in rig.cfg.can.node_ids)
    out = rig.core.tick(TickInput(t, rig.period_ns, fb, hb, None))
    kinds = {f.kind for f in out.status.faults}
    assert FaultKind.FK_FAILURE in kinds and out.status.estimate is None
    assert out.status.state == ServiceState.HOLD and rig.core.counters.fk_failures == 1
    last = rig.outputs[-1]
    if last.status.feedforward is None:
        assert out.group_target_mm == last.group_target_mm  # held where it was
    else:
        sent = [t - d for t, d in zip(last.group_target_mm, last.status.feedforward.offsets_mm)]
        assert out.group_target_mm == pytest.approx(sent, abs=1e-9)  # held where it was (the legs, not the load offsets)


def test_estop_latches_until_cleared_then_restarts():
    rig = fault_rig()
    out = rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    assert out.status.state == ServiceState.ESTOP and (0, Action.ESTOP) in out.controls
    rig.run(0.5, rig.angle(6.0, 3.0))
    assert all(fw.state == FirmwareState.ESTOP for fw in rig.sim.nodes)
    assert rig.core.state == ServiceState.ESTOP
    rig.tick(rig.angle(6.0, 3.0), Requests(clear=True))
    outs = rig.run(2.0, rig.angle(6.0, 3.0))
    assert outs[-1].status.state == ServiceState.ACTIVE


def test_stop_goes_to_neutral_then_disables():
    rig = fault_rig()
    rig.run(1.0, rig.angle(12.0, 0.0))
    outs = [rig.tick(None, Requests(stop=True))]
    outs += rig.run(3.0, until=lambda o: o.status.state == ServiceState.STOPPED)
    assert outs[-1].status.state == ServiceState.STOPPED
    est = [o.status.estimate for o in outs if o.group_target_mm is not None]
    assert math.hypot(est[-1].alpha_deg, est[-1].beta_deg) < 0.5
    assert any((0, Action.DISABLE) in o.controls for o in outs)
    assert all(fw.state == FirmwareState.IDLE for fw in rig.sim.nodes)
    assert len(outs) * rig.period_ns / 1e9 < rig.cfg.control.stop_timeout_s


def test_a_clear_that_reaches_the_actuators_late_is_not_taken_for_a_new_estop():
    """A starved simulator (or a busy bus) takes the CLEAR_FAULT 150 ms late; its ESTOP heartbeats meanwhile
    are stamped after the clear. They must not latch the e-stop again (they did with a 20 ms window)."""
    rig = fault_rig()
    rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    rig.run(0.5, rig.angle(6.0, 3.0))
    held, deliver = [], rig.sim.receive
    rig.sim.receive = held.append
    rig.tick(rig.angle(6.0, 3.0), Requests(clear=True))
    cleared_ns = rig.now_ns
    rig.run(0.15, rig.angle(6.0, 3.0))
    _, heartbeats = rig.bus.snapshot()
    late = [hb for hb in heartbeats if hb is not None and hb.state == FirmwareState.ESTOP and hb.stamp_ns > cleared_ns + 20e6]
    assert late, "no ESTOP heartbeat came after the clear: the test shows nothing"
    assert rig.core.state != ServiceState.ESTOP
    rig.sim.receive = deliver
    for frame in held:
        deliver(frame)
    outs = rig.run(2.0, rig.angle(6.0, 3.0))
    assert outs[-1].status.state == ServiceState.ACTIVE


def test_an_actuator_still_in_estop_after_the_grace_latches_the_estop_again():
    """The CLEAR_FAULT never takes (a held hardware e-stop): the service is e-stopped again within 0.6 s."""
    rig = fault_rig()
    rig.tick(rig.angle(6.0, 3.0), Requests(estop=True))
    rig.run(0.5, rig.angle(6.0, 3.0))
    rig.drop_tx = True
    rig.tick(rig.angle(6.0, 3.0), Requests(clear=True))
    assert rig.core.state != ServiceState.ESTOP  # the clear is taken ...
    outs = rig.run(0.8, rig.angle(6.0, 3.0), until=lambda o: o.status.state == ServiceState.ESTOP)
    assert outs[-1].status.state == ServiceState.ESTOP  # ... and the actuators' ESTOP latches it again
    assert 0.4 <= len(outs) * rig.period_ns / 1e9 <= 0.7
