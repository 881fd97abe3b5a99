"""Issue 25.2: a load estimate whose window holds late ticks is left out of the judgment and counted, in virtual time.

A late tick (``Rig.tick(periods=n)``: the plant ran on with the command held) leaves an interval of n periods
between two of the monitor's samples, and the tick after it moves the platform by what the held command left
undone. The 0.1 s quadratic fit of the estimator does not follow that jerk, so an estimate whose window holds such
an interval is not tested (``LoadsRecord.judged``), nor is a detector's window of which more than a quarter were
such estimates; both are counted (``LoadsRecord.left_out``).
"""

import random

import numpy as np
import pytest

from tests.support.loads import demo, demo_thrust, load_kinds
from tests.support.response import duct_rig, mismatch

WINDOW_S = 0.1  # the estimator's
DETECTOR_WINDOW_S = 0.8


def fly_with_late_ticks(rig, seconds: float, seed: int, every_s: float, judge_all: bool = False):
    """The demo (thrust steps, the wrong model) with a late tick of 2-8 periods every 0.5-1.5 × ``every_s``; the times of
    the samples after the late intervals."""
    if judge_all:
        rig.monitor.estimator.late_ns = 10**18  # no interval is late: every estimate is judged (what it was before)
    rng = random.Random(seed)
    t0 = rig.now_ns
    setpoint = demo(rig, t0)
    late_ns, outs = [], []
    next_late = t0 + int(rng.uniform(0.5, 1.5) * every_s * 1e9)
    while rig.now_ns < t0 + int(seconds * 1e9):
        t_s = (rig.now_ns - t0) / 1e9
        rig.sim.set_thrust(demo_thrust(t_s))
        periods = 1
        if rig.now_ns >= next_late:
            periods = rng.randint(2, 8)
            next_late = rig.now_ns + int(rng.uniform(0.5, 1.5) * every_s * 1e9)
        outs.append(rig.tick(setpoint(t_s), periods=periods))
        if periods > 1:
            late_ns.append(rig.now_ns)
    return outs, np.array(late_ns)


@pytest.mark.parametrize(
    ("sign", "every_s"), [(1.0, 1.0), (-1.0, 1.0), (1.0, 0.3)], ids=["plus-every-1s", "minus-every-1s", "plus-every-0.3s"]
)
def test_windows_that_hold_late_ticks_are_left_out_and_counted_and_raise_nothing(sign, every_s, capsys):
    rig = duct_rig(monitor=True, sim=mismatch(sign)).active()
    outs, late = fly_with_late_ticks(rig, 40.0 if every_s >= 1.0 else 20.0, seed=25, every_s=every_s)
    records = rig.loads
    left_out = [r for r in records if not r.judged]
    own = 0  # left out for a late interval in the estimate's own window
    for r in records:
        ago_s = (r.estimate_ns - late) / 1e9  # a window's stamp is its centre (its samples' mean: up to 20 ms early)
        inside = ((ago_s > -WINDOW_S / 2 + 0.01) & (ago_s < WINDOW_S / 2 - 0.01)).any()
        assert not r.judged or not inside, r.estimate_ns
        own += inside
        if not r.judged:  # its own window, or the detector's, held a late tick
            assert ((ago_s > -WINDOW_S / 2 - 0.03) & (ago_s < DETECTOR_WINDOW_S + WINDOW_S / 2)).any(), r.estimate_ns
    assert records[-1].left_out == len(left_out) == rig.monitor.left_out  # the count, in the record
    assert own >= 0.6 * WINDOW_S * 50 * len(late)  # about 5 estimates (at 50 Hz) hold each late interval
    assert all(r.duct_score == 0.0 and max(r.leg_scores) == 0.0 for r in left_out)
    assert not load_kinds(outs)  # no false finding while the loop is late
    judged = np.array([(*r.leg_scores, r.duct_score) for r in records if r.judged])
    level = records[-1].threshold
    with capsys.disabled():
        print(
            f"\n[report] demo {len(records) / 50:.0f} s with {len(late)} late ticks of 2-8 periods, mismatch {sign:+.0f}: "
            f"{len(left_out)} of {len(records)} estimates left out; largest statistic judged {judged.max():.1f} of {level:.1f}"
        )
    assert judged.max() < 0.75 * level  # the demo test's margin
    if every_s < 1.0:
        assert len(left_out) > 0.5 * len(records)  # a loop late this often leaves most windows unjudged
