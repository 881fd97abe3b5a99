"""The real-time tests' loop check (tests/support/loop_health.py) against loops ticked in virtual time."""

import pytest

from tests.support.loop_health import HELD_S, Mark, assert_never_held
from tvc.service.loop import LoopStats

PERIOD_NS = 5_000_000  # 200 Hz


def ticked(times_s: list[float]) -> LoopStats:
    """A 200 Hz loop's stats after ticks at ``times_s``, recorded as ``Service.run`` records them."""
    stats = LoopStats(PERIOD_NS)
    last = 0
    for t_s in times_s:
        now = round(t_s * 1e9)
        if now - last > 5 * PERIOD_NS:
            stats.stalls.append((now, now - last))
        stats.ticks += 1
        stats.last_tick_ns = last = now
    return stats


def every(period_s: float, seconds: float, start_s: float = 0.0) -> list[float]:
    return [start_s + k * period_s for k in range(1, round(seconds / period_s) + 1)]


def test_a_loop_on_time_and_a_starved_one_are_never_held():
    assert_never_held(ticked(every(0.005, 4.0)), Mark(0, 0), 4_000_000_000)
    # a starved host: 30 ms lost every 40 ms (a quarter of the ticks made), nothing held
    starved = [t for t in every(0.005, 4.0) if (t % 0.04) > 0.03 - 1e-9]
    assert_never_held(ticked(starved), Mark(0, 0), 4_000_000_000)


@pytest.mark.parametrize("rate_hz", [1.1, 2.0, 10.0])
def test_a_loop_that_ticks_only_now_and_then_is_held(rate_hz):
    """Gaps below ``HELD_S`` each, but a few ticks a second where 200 are scheduled: a loop waiting on something."""
    stats = ticked(every(1.0 / rate_hz, 4.0))
    with pytest.raises(AssertionError, match="held"):
        assert_never_held(stats, Mark(0, 0), 4_000_000_000)


def test_one_gap_of_a_second_is_held():
    times = every(0.005, 2.0) + every(0.005, 1.0, start_s=2.0 + HELD_S)
    with pytest.raises(AssertionError, match=r"held for 1\.0"):
        assert_never_held(ticked(times), Mark(0, 0), round(times[-1] * 1e9))


def test_a_loop_that_stopped_ticking_is_held_until_now():
    stats = ticked(every(0.005, 1.0))
    with pytest.raises(AssertionError, match=r"held for 2\.0"):
        assert_never_held(stats, Mark(0, 0), 3_000_000_000)
    with pytest.raises(AssertionError, match="did not tick"):
        assert_never_held(stats, Mark(1_500_000_000, stats.ticks), 3_000_000_000)
