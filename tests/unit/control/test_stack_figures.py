"""The figures the vcan tests flew in wall time, in virtual time: the same manoeuvres asked the way their autopilot
asks them (MAVLink pitch and yaw through the gimbal map, a 50 Hz stream), through the shipped core and the simulator.

- the scenario suite's paper circle (20° at 1 rad/s, to the reach's edge): its tracking RMS and largest error;
- the feedforward flight's steps (tests/vcan/test_feedforward_vcan.py) and its rate streams into the reach's
  edge: the goals of issue 16.1 (tests/unit/control/test_load_feedforward.py has them along other directions).

Over vcan those tests now only check that the stack flies them (the legs inside the stroke, the tilt moving).
"""

from __future__ import annotations

import math

import numpy as np

from tests.support.flight import Flight, circle
from tests.support.response import edge_excess_deg, step_response
from tests.support.rig import Rig
from tvc.control.status import ServiceState

STEPS = [(5.0, 0.0), (10.0, 0.0), (15.0, 0.0), (20.0, 0.0), (0.0, 12.0), (-8.0, -8.0)]  # (pitch°, yaw°)
EDGES = [(30.0, 0.0), (0.0, -30.0), (-21.2, 21.2)]  # (pitch°/s, yaw°/s)
OVERSHOOT_DEG, SETTLE_DEG, EDGE_DEG = 0.3, 0.2, 0.3  # issue 16.1
CIRCLE_RMS_DEG, CIRCLE_MAX_DEG = 0.08, 0.3  # measured 0.035° RMS, 0.16° max (the vcan bound was 2° RMS, 5° max)


def report(capsys, text: str) -> None:
    with capsys.disabled():
        print(f"\n[report] {text}")


def test_the_paper_circle_streamed_at_50_hz_tracks_within_0_08_deg_rms(capsys):
    f = Flight()
    every = round(f.rig.cfg.control.rate_hz / 50.0)  # a setpoint every 20 ms; the mailbox keeps the latest between
    errs, legs = [], []
    for k in range(round(10.0 * f.rig.cfg.control.rate_hz)):
        s = f.rig.tick(f.setpoint(circle(20.0)) if k % every == 0 else None).status
        f.t_s += f.rig.period_ns / 1e9
        legs.extend(s.legs_measured_mm)
        if f.t_s > 4.0:  # from rest: the first lap's approach left out
            assert s.state == ServiceState.ACTIVE and s.estimate and s.limited
            errs.append(math.hypot(s.estimate.alpha_deg - s.limited.alpha_deg, s.estimate.beta_deg - s.limited.beta_deg))
    e = np.array(errs)
    rms = float(np.sqrt(np.mean(e**2)))
    report(capsys, f"paper circle (20°, 1 rad/s) as a 50 Hz MAVLink stream: RMS {rms:.3f}°, max {e.max():.3f}°")
    assert rms <= CIRCLE_RMS_DEG and e.max() <= CIRCLE_MAX_DEG
    lim = f.rig.cfg.limits
    assert lim.stroke_min_mm <= min(legs) and max(legs) <= lim.stroke_max_mm


def test_the_vcan_flight_s_steps_and_edges_meet_the_feedforward_goals(capsys):
    m = Flight().map
    figures = {}
    for pitch, yaw in STEPS:
        a, b = m.tilt_for(math.radians(pitch), math.radians(yaw))
        figures[(pitch, yaw)] = step_response(Rig(control={"load_feedforward": True}).active(), math.degrees(a), math.degrees(b))
    excess = {}
    for pitch_rate, yaw_rate in EDGES:
        a, b = m.tilt_for(math.radians(pitch_rate) * 1e-3, math.radians(yaw_rate) * 1e-3)  # the direction from neutral
        phi = math.degrees(math.atan2(b, a))
        excess[(pitch_rate, yaw_rate)] = edge_excess_deg(Rig(control={"load_feedforward": True}).active(), phi)
    report(
        capsys,
        "the vcan flight's manoeuvres in virtual time (overshoot°/error° from 0.25 s; past the edge°): "
        + "; ".join(f"step {p:g},{y:g}: {f.overshoot_deg:.3f}/{f.settle_error_deg:.3f}" for (p, y), f in figures.items())
        + "; "
        + "; ".join(f"edge {p:g},{y:g}°/s: {x:.3f}" for (p, y), x in excess.items()),
    )
    for f in figures.values():
        assert f.overshoot_deg <= OVERSHOOT_DEG and f.settle_error_deg <= SETTLE_DEG, f
    assert max(excess.values()) <= EDGE_DEG
    assert min(f.overshoot_deg for f in figures.values()) > 0.0  # measured, not a flat line
