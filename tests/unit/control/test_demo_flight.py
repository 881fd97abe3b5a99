"""`tvc demo`'s flight in virtual time: the demo script as its autopilot streams it (50 Hz, through the gimbal
device's map), the propeller slowing and the rope of ``demo_load_events``, the load monitor in the loop. The figures
the real-time demo and review tests once judged on the host's clock (tracking, the rope found and reported, the
thrust followed, the steps' overshoot and settling) are judged here, exactly, for every host.
"""

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest

from firmware_sim.plant import ExtraLoads
from tests.support.response import DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG
from tests.support.rig import Rig
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import FaultRaised
from tvc.faults import FaultAction, FaultKind
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.protocol.codec import SimLoadQuantity
from tvc.tools.demo import demo_load_events
from tvc.tools.demo_flight import demo_script
from tvc.tools.step_response import StepRule, TiltSeries, find_steps

STREAM_S = 0.02  # the demo's autopilot: 50 Hz


@dataclass
class Flight:
    rig: Rig
    outs: list
    raw: TiltSeries  # the setpoints as the device put them into the mailbox
    rope_s: float  # when the rope caught the duct, since the script's start
    slow_s: float  # when the propeller slowed
    t0_ns: int  # the script's start on the rig's clock


def series(t, alpha, beta) -> TiltSeries:
    return TiltSeries(tuple(float(x) for x in t), tuple(float(x) for x in alpha), tuple(float(x) for x in beta))


def fly_demo(duration_s: float | None = None, monitor: bool = True, **overrides) -> Flight:
    """The demo script scaled to ``duration_s`` (``tvc demo --duration-s``), streamed as its autopilot does."""
    rig = Rig(monitor=monitor, **overrides).active()
    flight = demo_script()
    scale = duration_s / flight.duration_s if duration_s else 1.0
    cfg = rig.cfg
    device = GimbalMap(cfg.mavlink.mount_rpy_deg, rig.core.ws.reach_rad() + math.radians(1.0))  # as GimbalDevice's
    events = list(demo_load_events(flight, cfg))
    slow_s, rope_s = (scale * e.at_s for e in events)
    t0, next_send, outs, raw = rig.now_ns, 0.0, [], ([], [], [])
    while (t_s := (rig.now_ns - t0) / 1e9) < scale * flight.duration_s:
        while events and t_s >= scale * events[0].at_s:
            ev = events.pop(0)
            if ev.quantity == SimLoadQuantity.THRUST:
                rig.sim.set_thrust(ev.value_n)
            else:
                rig.sim.set_extra_loads(ExtraLoads(lateral_n=(ev.value_n, 0.0)))
        sp = None
        if t_s >= next_send:
            next_send += STREAM_S
            script = flight.at(t_s / scale, 0)
            # the autopilot sends (pitch, yaw) = (β, α); the device maps them to a tilt
            tilt = None if script is None else device.tilt_for(script.beta_rad, script.alpha_rad)
            if tilt is not None:
                sp = Setpoint(SetpointMode.ANGLE, rig.now_ns, "mavlink", *tilt)
            # none sent: a gap, as the review marks one in a recording's setpoints
            sample = (math.nan, math.nan) if tilt is None else (math.degrees(tilt[0]), math.degrees(tilt[1]))
            for series_, x in zip(raw, (t_s, *sample), strict=True):
                series_.append(x)
        outs.append(rig.tick(sp))
    return Flight(rig, outs, series(*raw), rope_s, slow_s, t0)


def steps_of(f: Flight):
    t = np.arange(1, len(f.outs) + 1) / f.rig.cfg.control.rate_hz
    lim = series(t, [o.status.limited.alpha_deg for o in f.outs], [o.status.limited.beta_deg for o in f.outs])
    est = series(t, [o.status.estimate.alpha_deg for o in f.outs], [o.status.estimate.beta_deg for o in f.outs])
    return find_steps(f.raw, lim, est, StepRule(hold_min_s=0.8))


def faults_of(f: Flight):
    """(t since the start, the fault raised) of every tick."""
    rate_hz = f.rig.cfg.control.rate_hz
    return [((k + 1) / rate_hz, e) for k, o in enumerate(f.outs) for e in o.events if isinstance(e, FaultRaised)]


@pytest.fixture(scope="module")
def demo16() -> Flight:
    """`tvc demo --duration-s 16` (the default run's in-process demo), the load monitor on."""
    return fly_demo(16.0, control={"load_monitor": True})


def test_the_16_s_demo_tracks_finds_the_rope_and_follows_the_thrust(demo16, capsys):
    f = demo16
    err = np.array(
        [
            [o.status.estimate.alpha_deg - o.status.limited.alpha_deg, o.status.estimate.beta_deg - o.status.limited.beta_deg]
            for o in f.outs
        ]
    )
    rms = np.sqrt(np.mean(err**2, axis=0))
    faults = faults_of(f)
    thrust = [((r.estimate_ns - f.t0_ns) / 1e9, r.thrust_n) for r in f.rig.loads]
    before = np.median([v for t, v in thrust if f.slow_s - 2.0 < t < f.slow_s])
    after = np.median([v for t, v in thrust if f.slow_s + 2.0 < t])
    with capsys.disabled():
        print(
            f"\n[report] demo 16 s in virtual time: tracking RMS α {rms[0]:.3f}°, β {rms[1]:.3f}°; faults "
            + ", ".join(f"{t:.2f} s {e.kind.value} {e.action.value}" for t, e in faults)
            + f"; rope at {f.rope_s:.2f} s; thrust {before:.1f} N, then {after:.1f} N"
        )
    assert rms.max() < 0.5  # the steps and the sped-up circle included (the review's RMS: estimate − limited)
    # the rope, and nothing else: found within a second, attributed to the duct, reported and not acted on
    assert [(e.kind, e.action) for _, e in faults] == [(FaultKind.DUCT_FOULING, FaultAction.REPORT)], faults
    assert 0.0 < faults[0][0] - f.rope_s < 1.0
    assert all(o.status.state.value == "active" for o in f.outs)
    # the review finds the script's steps (held 1.4 s at this scale); the feedforward on: issue 16.1's ≤ 0.3° from rest
    steps = steps_of(f)
    assert [s.final_deg for s in steps] == [pytest.approx(d, abs=1e-6) for d in [*DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG]]
    # (the first from the circle's motion: 0.311°); each within 0.2° half a second after its jump
    assert steps[0].overshoot_deg <= 0.4 and all(s.overshoot_deg <= 0.3 for s in steps[1:]), steps
    assert all(s.settling[1].from_setpoint_s < 0.5 for s in steps), steps
    # the propeller slows from 200 to 120 N as the steps begin: the load monitor's thrust follows it
    assert before == pytest.approx(200.0, abs=5.0) and after == pytest.approx(120.0, abs=5.0)


def test_the_demo_script_s_steps_with_the_feedforward_off_overshoot_by_0_9_to_1_7_deg(capsys):
    """The conditions of the docs' figures (docs/model-in-the-loop.md: 0.94-1.66° from rest, feedforward off):
    the demo script at full length, the load monitor off; the review's step finder over the 200 Hz series."""
    f = fly_demo(None, monitor=False, control={"load_feedforward": False, "load_monitor": False})
    steps = steps_of(f)
    with capsys.disabled():
        print(
            "\n[report] the demo's steps, feedforward off: "
            + "; ".join(
                f"{s.size_deg:.1f}° to {s.final_deg}: overshoot {s.overshoot_deg:.3f}°, within 0.2° "
                f"{s.settling[1].from_setpoint_s:.3f} s"
                for s in steps
            )
        )
    assert [s.final_deg for s in steps] == [pytest.approx(d, abs=1e-6) for d in [*DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG]]
    # the script's 3 s steps and the 3 s link loss
    assert [b.t_s - a.t_s for a, b in itertools.pairwise(steps)] == pytest.approx([3.0, 3.0, 6.0, 3.0], abs=STREAM_S)
    # the first step starts from the circle's motion (the limited setpoint moving), with less to overshoot
    assert 0.4 <= steps[0].overshoot_deg <= 1.7
    assert all(0.9 <= s.overshoot_deg <= 1.7 for s in steps[1:]), steps
    for s in steps:
        s05, s02 = s.settling
        assert s05.from_setpoint_s is not None and s02.from_setpoint_s is not None
        assert s05.from_setpoint_s <= s02.from_setpoint_s < 1.0
