"""What a real-time test asserts about its control loop: that it was never held.

A real-time test runs on a host whose speed it does not choose: a neighbour may take the CPU away for tens of
milliseconds at a time, for seconds on end. So what these tests judge of the loop is what holds on any host that
runs them at all (docs/testing.md, "Virtual time and real time"): the loop kept ticking, it was not *held*.
A loop waiting on a dead router, a full disk or a flooded socket waits for seconds, or ticks only when the wait
lets it; a starved one loses tens of milliseconds at a time and keeps most of its ticks. Both halves are judged:

- no gap between two ticks of ``HELD_S`` or more (the loop's own record of its gaps, ``LoopStats.stalls``);
- at least ``MIN_TICK_SHARE`` of the ticks its rate schedules in the window (a tenth: a starved host makes
  half of them or more; a loop ticking at 1.1 Hz instead of 200 Hz makes 0.55 %).

The precision of the loop (late ticks, tracking, detection times) is not judged here: the virtual-time tests
assert it, exactly, for every host.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

HELD_S = 1.0
MIN_TICK_SHARE = 0.1


class _Stats(Protocol):
    period_ns: int
    ticks: int
    last_tick_ns: int
    stalls: object


@dataclass(frozen=True)
class Mark:
    """The loop's tick count at one moment (the start of a test's window)."""

    t_ns: int
    ticks: int

    @classmethod
    def of(cls, stats: _Stats) -> Mark:
        return cls(time.monotonic_ns(), stats.ticks)


def longest_gap_s(stats, since_ns: int, until_ns: int | None = None) -> float:
    """The longest time between two ticks of a running service's loop (``tvc.service.loop.LoopStats``) in a
    window, the time since its last tick included: the loop's own record of its stalls."""
    until_ns = time.monotonic_ns() if until_ns is None else until_ns
    gaps = [gap for at, gap in list(stats.stalls) if since_ns <= at <= until_ns]
    return max([*gaps, until_ns - max(stats.last_tick_ns, since_ns)]) / 1e9


def assert_ticked(ticks: int, seconds: float, rate_hz: float, what: str = "the loop") -> None:
    """At least ``MIN_TICK_SHARE`` of the ticks ``rate_hz`` schedules in ``seconds``."""
    assert seconds > 0.0, f"{what}: an empty window judges nothing"
    wanted = MIN_TICK_SHARE * rate_hz * seconds
    assert ticks >= wanted, f"{what} made {ticks} ticks in {seconds:.2f} s: held (at least {wanted:.0f} for {rate_hz:g} Hz)"


def assert_never_held(stats, since: Mark, until_ns: int | None = None) -> None:
    """From ``since`` (a ``Mark``) to ``until_ns`` (now): the loop ticked, no gap of ``HELD_S`` or more between two
    ticks, and at least ``MIN_TICK_SHARE`` of its scheduled ticks."""
    until_ns = time.monotonic_ns() if until_ns is None else until_ns
    assert stats.last_tick_ns > since.t_ns, "the loop did not tick at all"
    gap_s = longest_gap_s(stats, since.t_ns, until_ns)
    assert gap_s < HELD_S, f"the loop was held for {gap_s:.3f} s"
    assert_ticked(stats.ticks - since.ticks, (until_ns - since.t_ns) / 1e9, 1e9 / stats.period_ns)
