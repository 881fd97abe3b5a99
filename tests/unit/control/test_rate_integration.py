"""A rate setpoint's travel is rate × the time that passed, late ticks included (the ArduSub RC-rate stream)."""

import math

import pytest

from tests.support.rig import MS, Rig
from tvc.control.setpoint import Setpoint, SetpointMode

RATE_DEG_S = 30.0


def test_a_rate_stream_integrates_the_commanded_travel_across_late_ticks():
    rig = Rig().active()
    rig.run(1.0, rig.angle(0.0, 0.0))
    start = rig.outputs[-1].status.limited.beta_deg
    nominal = rig.period_ns
    held_ns = 0
    for i in range(40):  # 0.4 s of nominal ticks with every fourth one 25 ms late (a loaded machine)
        rig.period_ns = 25 * MS if i % 4 == 3 else nominal
        held_ns += rig.period_ns
        rig.tick(Setpoint(SetpointMode.RATE, rig.now_ns + rig.period_ns, "test", beta_rate_rads=math.radians(RATE_DEG_S)))
    rig.period_ns = nominal
    outs = rig.run(1.0, Setpoint(SetpointMode.RATE, 0, "test"))  # released: rate 0
    travel = outs[-1].status.limited.beta_deg - start
    assert travel == pytest.approx(RATE_DEG_S * held_ns / 1e9, abs=0.05)  # 0.4 s held: 12° (the clamped dt lost 4.5°)
    assert outs[-1].status.estimate.beta_deg - start == pytest.approx(travel, abs=0.3)
