"""Fouling and wear detection (tvc.control.fouling, issue 16.4) with the load monitor in the loop, in virtual time.

The rig runs the service's load monitor after every tick and hands its findings to the next tick, as the
service loop does. The simulator adds what the model does not know (``firmware_sim.plant.ExtraLoads``).
"""

import itertools
import math
import random
from dataclasses import replace

import numpy as np
import pytest

from firmware_sim.plant import ExtraLoads
from tests.support.loads import demo, demo_thrust, fly, load_kinds
from tests.support.response import duct_rig, mismatch
from tvc.config import load_config
from tvc.control.driver import LOADS_DEFER_MAX, TareNote, TareOutcome
from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle
from tvc.control.status import FaultRaised, ServiceState
from tvc.control.tick import Requests
from tvc.errors import ConfigError
from tvc.faults import FaultAction, FaultKind
from tvc.protocol.codec import Action


def sweep(rig, axis: str = "alpha"):
    """A 12° sweep at 0.75 Hz (57°/s, 266°/s², within the default limits) about one axis: α moves leg 1 at up to
    55 mm/s (legs 2 and 3 at half that), β legs 2 and 3 (leg 1 hardly); a moving leg reverses every 0.67 s."""
    w = 2 * math.pi * 0.75

    def at(t_s: float) -> Setpoint:
        x = math.radians(12.0) * math.sin(w * t_s)
        return Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", x if axis == "alpha" else 0.0, x if axis == "beta" else 0.0)

    return at


def raised(outs, kind):
    return [(o.status, e) for o in outs for e in o.events if isinstance(e, FaultRaised) and e.kind == kind]


def test_report_is_offered_for_the_load_faults_only():
    cfg = load_config()
    assert cfg.control.load_monitor is True  # on by default since issue 25 (docs/model-in-the-loop.md)
    assert cfg.mavlink.load_findings_block_arming is False  # a finding is reported: ArduPilot's mount stays healthy
    assert cfg.control.fault_actions.duct_fouling == FaultAction.REPORT  # the defaults: report only
    assert cfg.control.fault_actions.leg_friction == FaultAction.REPORT
    held = load_config(overrides={"control": {"fault_actions": {"leg_friction": "hold", "duct_fouling": "disable"}}})
    assert held.control.fault_actions.for_kind(FaultKind.LEG_FRICTION) == FaultAction.HOLD
    assert held.control.fault_actions.for_kind(FaultKind.DUCT_FOULING) == FaultAction.DISABLE
    with pytest.raises(ConfigError, match=r"control\.fault_actions\.silent: 'report' is not one of 'hold', 'disable'"):
        load_config(overrides={"control": {"fault_actions": {"silent": "report"}}})
    with pytest.raises(ConfigError, match=r"control\.fouling_tolerance_n"):
        load_config(overrides={"control": {"fouling_tolerance_n": 0.0}})


ANOMALIES = [
    ("rope in the duct, 20 N", ExtraLoads(lateral_n=(0.0, 20.0)), "alpha", FaultKind.DUCT_FOULING, None),
    ("leg 1 Coulomb 30 N", ExtraLoads(coulomb_n=(30.0, 0.0, 0.0)), "alpha", FaultKind.LEG_FRICTION, 0),
    ("leg 1 viscous 200 N·s/m", ExtraLoads(viscous_nsm=(200.0, 0.0, 0.0)), "alpha", FaultKind.LEG_FRICTION, 0),
    ("leg 2 viscous 200 N·s/m", ExtraLoads(viscous_nsm=(0.0, 200.0, 0.0)), "beta", FaultKind.LEG_FRICTION, 1),
    ("leg 3 Coulomb 30 N", ExtraLoads(coulomb_n=(0.0, 0.0, 30.0)), "beta", FaultKind.LEG_FRICTION, 2),
]


@pytest.mark.parametrize("plant", ["matched", "mismatched"])
@pytest.mark.parametrize("name, extra, axis, kind, leg", ANOMALIES, ids=[a[0] for a in ANOMALIES])
def test_each_anomaly_is_found_within_1_s_and_attributed(plant, name, extra, axis, kind, leg, capsys):
    """A sweep that moves the leg concerned at up to 55 mm/s (friction shows only in motion), duct loads at 2.5 m/s
    and 2 N RMS force noise, the model matched or issue 16.2's mismatch; 8 s to learn, then the anomaly."""
    sim = {"mismatch": {"force_noise_n": 2.0}} if plant == "matched" else mismatch(1.0)
    rig = duct_rig(monitor=True, sim=sim).active()
    t0 = rig.now_ns
    quiet = fly(rig, 8.0, sweep(rig, axis), t0_ns=t0)
    assert not load_kinds(quiet)  # nothing before
    rig.sim.set_extra_loads(extra)
    outs = fly(rig, 2.0, sweep(rig, axis), t0_ns=t0)
    found = raised(outs, kind)
    assert found, f"{name}: not found in 2 s"
    status, event = found[0]
    delay_s = (rig.outputs.index(next(o for o in outs if event in o.events)) - rig.outputs.index(outs[0]) + 1) / 200.0
    with capsys.disabled():
        print(f"\n[report] {name}, model {plant}: {kind.value} leg {event.leg} after {delay_s:.2f} s ({event.detail})")
    assert delay_s <= 1.0
    assert event.leg == leg and event.action == FaultAction.REPORT
    assert load_kinds(outs) == {(kind, leg)}  # attributed to the one it is, and nothing else
    assert status.state == ServiceState.ACTIVE  # reported only


def test_a_reported_fault_never_holds_or_disables_the_thruster():
    rig = duct_rig(monitor=True, sim={"mismatch": {"force_noise_n": 2.0}}).active()
    fly(rig, 4.0, sweep(rig))
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(25.0, 0.0)))
    outs = fly(rig, 4.0, sweep(rig))
    assert raised(outs, FaultKind.DUCT_FOULING)
    on = [o for o in outs if any(f.kind == FaultKind.DUCT_FOULING for f in o.status.faults)]
    assert len(on) > 200  # active for seconds, in the status (MAVLink's failure flags come from there)
    assert all(o.status.state == ServiceState.ACTIVE and o.group_target_mm is not None for o in on)
    assert not any(a in (Action.DISABLE, Action.ESTOP) for o in on for _, a in o.controls)
    est = [o.status.estimate.alpha_deg for o in on]
    assert max(est) > 10.0 and min(est) < -10.0  # still following the sweep


def test_a_load_fault_configured_to_hold_holds():
    rig = duct_rig(monitor=True, control={"fault_actions": {"duct_fouling": "hold"}}).active()
    fly(rig, 4.0, sweep(rig))
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(25.0, 0.0)))
    outs = fly(rig, 2.0, sweep(rig))
    found = raised(outs, FaultKind.DUCT_FOULING)
    assert found and found[0][1].action == FaultAction.HOLD
    assert rig.state == ServiceState.HOLD


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["plus", "minus"])
def test_no_false_alarm_over_the_demo_with_thrust_steps_noise_and_a_wrong_model(sign, capsys):
    """Issue 16.4's no-false-alarm case: the demo script (circle, steps, link loss, return) over and over, duct loads at
    2.5 m/s, thrust steps every 5 s, issue 16.2's mismatch (both corners) with 2 N RMS noise; 130 s of virtual time
    (the 10 minutes of the goal: `python3 -m tests.bench.soak`, outside the default run)."""
    rig = duct_rig(monitor=True, sim=mismatch(sign)).active()
    t0 = rig.now_ns
    outs = fly(rig, 130.0, demo(rig, t0), demo_thrust, t0_ns=t0)
    assert not load_kinds(outs)
    scores = np.array([(*r.leg_scores, r.duct_score) for r in rig.loads])
    threshold = rig.loads[-1].threshold
    thrust = np.array([r.thrust_n for r in rig.loads])
    with capsys.disabled():
        print(
            f"\n[report] demo 130 s, mismatch {sign:+.0f}: no finding; largest statistics legs "
            f"{scores[:, :3].max(axis=0).round(1).tolist()}, duct {scores[:, 3].max():.1f}, alarm level {threshold:.1f}; "
            f"{len(rig.loads)} estimates, thrust {thrust.min():.0f}-{thrust.max():.0f} N"
        )
    assert len(rig.loads) >= 0.95 * 50 * 120  # 50 Hz while active (not during the link loss's neutral: it stays active)
    assert scores.max() < 0.75 * threshold  # with a margin


def test_a_monitor_left_half_its_slack_raises_no_false_alarm_and_still_finds_a_rope(capsys):
    """The service runs a half of the monitor's work only where a tick leaves 2 ms of slack (tvc.service.loop); a
    loaded computer leaves it less. Half of its chances refused at random: the demo with the wrong model for 60 s,
    then a 20 N rope in a sweep, as in the tests above."""
    rig = duct_rig(monitor=True, sim=mismatch(1.0)).active()
    rng = random.Random(16)
    rig.monitor_slack = lambda: rng.random() < 0.5
    t0 = rig.now_ns
    outs = fly(rig, 60.0, demo(rig, t0), demo_thrust, t0_ns=t0)
    quiet = len(rig.loads)
    scores = np.array([(*r.leg_scores, r.duct_score) for r in rig.loads])
    threshold = rig.loads[-1].threshold
    sweeping = fly(rig, 8.0, sweep(rig), t0_ns=t0)
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(0.0, 20.0)))
    fouled = fly(rig, 2.0, sweep(rig), t0_ns=t0)
    found = raised(fouled, FaultKind.DUCT_FOULING)
    delay_s = None
    if found:
        delay_s = (
            rig.outputs.index(next(o for o in fouled if found[0][1] in o.events)) - rig.outputs.index(fouled[0]) + 1
        ) / 200.0
    with capsys.disabled():
        print(
            f"\n[report] monitor with half its slack: {quiet / 60.0:.1f} estimates/s, no-false-alarm statistics up to "
            f"{scores.max():.1f} (level {threshold:.1f}); the rope found after {delay_s} s"
        )
    # the rate the test means: 50 Hz when every half has slack; with half of it, 43 Hz (an estimate made is tested
    # before the next is made; it was 30-40 Hz when a new estimate overwrote the one waiting for its test)
    assert 40.0 <= quiet / 60.0 <= 46.0
    assert not load_kinds(outs) and not load_kinds(sweeping) and scores.max() < 0.75 * threshold
    assert delay_s is not None and delay_s <= 1.0 and load_kinds(fouled) == {(FaultKind.DUCT_FOULING, None)}


def test_a_monitor_never_given_slack_still_does_a_half_every_eleventh_step():
    """A computer too slow for the slack rule: every half put off ``LOADS_DEFER_MAX`` steps in a row is done in
    the next one anyway, so the monitor slows down (50 Hz of estimates become 200 / 11 / 2 = 9.1 Hz) instead of
    stopping."""
    rig = duct_rig(monitor=True).active()
    rig.monitor_slack = lambda: False
    outs = rig.run(4.0, rig.angle(8.0, 4.0))
    worked = [k for k, o in enumerate(outs) if o.loads_worked]
    assert worked and all(b - a == LOADS_DEFER_MAX + 1 for a, b in itertools.pairwise(worked))
    assert all(o.loads_deferred for k, o in enumerate(outs) if k not in worked and k > worked[0])
    records = sum(o.loads is not None for o in outs)
    assert records == pytest.approx(len(worked) / 2, abs=1) and records / 4.0 > 8.0


def test_a_tare_at_rest_zeros_the_readings_and_one_while_moving_fails_and_keeps_the_zero():
    """The monitor's tare (`tvc tare`, a request to the step): 25 estimates at rest make the thrust read 0; a leg
    moving fails it; one asked while not active is refused."""
    rig = duct_rig(monitor=True, sim=mismatch(1.0), platform={"thrust_n": 0.0}).active()
    monitor = rig.monitor
    assert monitor is not None
    rig.sim.set_thrust(0.0)
    hold = Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.0, 0.0)
    tare = Requests(tare=True)

    def outcome(outs) -> list[TareNote]:
        return [n for o in outs for n in o.notes if isinstance(n, TareNote)]

    for _ in range(200):
        rig.tick(replace(hold, stamp_ns=rig.now_ns))
    before = np.mean([r.thrust_n for r in rig.loads[-20:]])
    outs = [rig.tick(replace(hold, stamp_ns=rig.now_ns), tare)]
    outs += [rig.tick(replace(hold, stamp_ns=rig.now_ns)) for _ in range(200)]
    started, made = outcome(outs)
    assert started.outcome == TareOutcome.STARTED and made.outcome == TareOutcome.DONE
    done = made.result
    assert done is not None and done.done and done.thrust_before_n == pytest.approx(before, abs=2.0)
    assert abs(before) > 10.0 and abs(np.mean([r.thrust_n for r in rig.loads[-20:]])) < 2.0
    assert np.allclose(monitor.estimator.force_zero_n, done.force_zero_n)
    assert not load_kinds(rig.outputs)  # the detector started again with the new zero: nothing found
    t0 = rig.now_ns
    outs = [rig.tick(replace(hold, stamp_ns=rig.now_ns), tare)]
    for _ in range(200):
        a, b = paper_circle((rig.now_ns - t0) / 1e9)
        outs.append(rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.7 * a, 0.7 * b)))
    started, moving = outcome(outs)
    failed = moving.result
    assert moving.outcome == TareOutcome.FAILED and failed is not None and not failed.done and failed.reason == "moving"
    assert failed.force_zero_n == done.force_zero_n  # the zero stays as it was
    # asked, then the service leaves active before the tare is made: it fails, never made later
    outs = [rig.tick(replace(hold, stamp_ns=rig.now_ns), tare), rig.tick(None, Requests(estop=True))]
    started, left = outcome(outs)
    late = left.result
    assert rig.state == ServiceState.ESTOP and left.outcome == TareOutcome.FAILED
    refused = outcome([rig.tick(None, tare)])
    assert [(n.outcome, n.reason) for n in refused] == [(TareOutcome.REFUSED, "the service is estop, not active")]
    assert late is not None and not late.done and late.reason == "not_active"
