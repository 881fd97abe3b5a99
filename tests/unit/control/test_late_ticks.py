"""Late ticks in virtual time: the loop ticks 2-4 periods after the last while the plant runs on (a starved process).

A seeded autopilot asks for tilts on and beyond the limit (0-25°, a new one every 0.2-1 s) at 200 Hz for 20 s. On
time the driver's estimate of the tilt passed the 20° limit by 0.12° at most; with 20-60 % of the ticks late by
0.16° at most, the legs 0.73 mm or more inside the stroke. The commanded tilt (the limited setpoint) never passes
the limit. Late ticks of a few periods do not explain the 20.8-22.6° a starved CI host showed in the MAVLink fuzz
(tests/integration/test_fuzz_mavlink.py); stalls of 50-100 ms did, until the driver set the actuators' command
watchdog short (``control.actuator_watchdog_ms``, the last tests).
"""

import math
import random

import pytest

from tests.support.rig import Rig
from tvc.mechanism.kinematics import tilt_angle_rad


def tilt_deg(alpha_deg: float, beta_deg: float) -> float:
    return math.degrees(tilt_angle_rad(math.radians(alpha_deg), math.radians(beta_deg)))


def fly(late_fraction: float, seed: int, seconds: float = 20.0, periods_late=(2, 2, 3, 4), watchdog_ms=None):
    rig = Rig(**({} if watchdog_ms is None else {"control": {"actuator_watchdog_ms": watchdog_ms}})).active()
    rng = random.Random(seed)
    lim = rig.cfg.limits
    worst = commanded = 0.0
    past_stroke_mm = -math.inf
    late = ticks = 0
    next_s, target = 0.0, (0.0, 0.0)
    start_ns = rig.now_ns
    while (t := (rig.now_ns - start_ns) / 1e9) < seconds:
        if t >= next_s:
            next_s = t + rng.uniform(0.2, 1.0)
            phi, r = rng.uniform(0.0, 2.0 * math.pi), rng.choice([0.0, 15.0, 20.0, 25.0])
            target = (r * math.cos(phi), r * math.sin(phi))
        periods = 1 if rng.random() >= late_fraction else rng.choice(periods_late)
        late += periods > 1
        ticks += 1
        out = rig.tick(rig.angle(*target), periods=periods)
        st = out.status
        if st.estimate is not None:
            worst = max(worst, tilt_deg(st.estimate.alpha_deg, st.estimate.beta_deg))
        if st.limited is not None:
            commanded = max(commanded, tilt_deg(st.limited.alpha_deg, st.limited.beta_deg))
        if st.legs_measured_mm is not None:
            past_stroke_mm = max(
                past_stroke_mm, *(max(x - lim.stroke_max_mm, lim.stroke_min_mm - x) for x in st.legs_measured_mm)
            )
    return rig, worst, commanded, past_stroke_mm, late / ticks


@pytest.mark.parametrize(("late_fraction", "excess_deg"), [(0.0, 0.3), (0.2, 0.3), (0.4, 0.3), (0.6, 0.3)])
def test_late_ticks_keep_the_tilt_near_its_limit_and_the_legs_inside_the_stroke(late_fraction, excess_deg, capsys):
    rig, worst, commanded, past_stroke_mm, measured = fly(late_fraction, seed=2)
    tilt_max = rig.cfg.limits.tilt_max_deg
    with capsys.disabled():
        print(
            f"\n[report] {measured:.0%} of the ticks late: tilt estimate up to {worst:.2f}° (limit {tilt_max}°), "
            f"commanded {commanded:.2f}°, legs {past_stroke_mm:+.2f} mm from the stroke's ends at most"
        )
    assert measured == pytest.approx(late_fraction, abs=0.03)
    assert commanded <= tilt_max + 1e-6 and worst > tilt_max - 1.0  # the script reaches the limit
    assert worst <= tilt_max + excess_deg and past_stroke_mm < 0.0
    assert rig.state.value == "active" and not rig.outputs[-1].status.faults


@pytest.mark.parametrize(
    ("watchdog_ms", "says"),
    [(25, "the driver's 25 ms"), (None, "the firmware's own 200 ms (the default)")],
)
def test_stalls_of_50_to_100_ms_hold_the_legs_with_the_actuator_watchdog_set_short(watchdog_ms, says, capsys):
    """A stall of 10-20 periods: the last target leads the trajectory by the feedforward's offsets (the force to
    accelerate the platform and to overcome the legs' damping, as length over Kp). With the firmware's own 200 ms
    watchdog the actuators follow it for the whole stall and the legs run past the commanded pose (21.58° for
    18.03° commanded, a leg 0.04 mm from its stroke's end); with the driver's 25 ms (``actuator_watchdog_ms``, set
    before each ENABLE) they hold their lengths after five periods, and the next target resumes them
    (docs/model-in-the-loop.md, "Stalls")."""
    rig, worst, commanded, past_stroke_mm, measured = fly(0.2, seed=2, periods_late=(10, 20), watchdog_ms=watchdog_ms)
    tilt_max = rig.cfg.limits.tilt_max_deg
    with capsys.disabled():
        print(
            f"\n[report] stalls of 50-100 ms on {measured:.0%} of the ticks, actuator watchdog {says}: tilt estimate "
            f"up to {worst:.2f}° (limit {tilt_max}°), commanded {commanded:.2f}°, legs {past_stroke_mm:+.2f} mm from "
            "the stroke's ends"
        )
    assert commanded <= tilt_max + 1e-6 and past_stroke_mm < 0.0
    assert rig.state.value == "active"
    if watchdog_ms is None:
        assert worst > tilt_max + 1.0  # what the short watchdog removes: this test fails if it stops mattering
    else:
        assert worst <= tilt_max + 0.3 and past_stroke_mm < -0.2  # the bound of a loop on time
