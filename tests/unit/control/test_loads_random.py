"""Issue 25's randomized load suite, a seeded subset in the default run (the whole suite, 240 trials and 10 minutes
of clean flight at each corner: ``python3 -m tests.bench.loads_sweep``, docs/model-in-the-loop.md).

Each trial draws a rope (20-60 N, any direction), a Coulomb (30-80 N) or a viscous friction (200-600 N·s/m, the leg
moved at 40 mm/s or more) on a random leg, a trajectory (circle, sweep, steps, hold), a pose, an onset and a corner of
issue 16.2's wrong model, and flies it through the rig (the shipped ``Driver.step``, the load monitor in it). The
seeds here are not the bench's 0-203, which issue 25's detector was developed on.

Issue 25's goals (the right finding within 1 s in 95 % of trials, none missed for 3 s) are NOT met by the shipped
detector (16.4's: about 22 % within 1 s) nor by ``tvc.control.fouling.ISSUE25`` (about 82-94 %, and a false leg
finding in the demo): these tests assert what holds, no false finding before a load and in clean flight, and report
the detection times.
"""

import pytest

from tests.bench.loads_sweep import GOAL_S, clean, draw, trial

pytestmark = pytest.mark.parallel

SEEDS = [1000, 1001, 1002]  # a Coulomb and a viscous friction (−), a rope (+)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_random_load_raises_no_false_finding_before_it_and_its_detection_is_reported(seed, capsys):
    r = trial(seed)
    with capsys.disabled():
        print(f"\n[report] trial {seed}: {r['kind']} leg {r['leg']} {r['size']:.0f} on a {r['trajectory']}, mismatch "
              f"{r['sign']:+.0f}: found after {r['detect_s']} s (goal {GOAL_S} s), first {r['first']}")  # fmt: skip
    assert not r["false"], r  # nothing before the onset
    assert r["max_statistic_before"] < r.get("alarm_level", 23.0), r


def test_the_subset_covers_every_kind_trajectory_and_corner():
    trials = [draw(s) for s in SEEDS]
    assert {t.kind for t in trials} == {"rope", "coulomb", "viscous"}
    assert {t.sign for t in trials} == {1.0, -1.0}
    assert all(t.leg_speed_mm_s >= 40.0 for t in trials if t.kind == "viscous")


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["plus", "minus"])
def test_a_clean_flight_finds_nothing_with_a_margin(sign, capsys):
    """30 s of the trials' trajectories with the demo's thrust steps, no load (10 minutes: the bench)."""
    c = clean(sign, 0.5, seed=7)
    with capsys.disabled():
        print(f"\n[report] clean 30 s, mismatch {sign:+.0f}: {c}")
    assert c["false_findings"] == []
    assert c["largest_over_level"] < 0.75  # the demo test's margin (the goal, 0.6, is not met by the shipped detector)
