"""A real-time test's control loop, judged over the test's own window.

On the hosts CI runs on, a neighbour can take a virtual CPU away for 10-30 ms at a time and for seconds on
end: the same in-process demo ran 4 % of its ticks late one minute and 37 % the next. What a test asserts is
split accordingly (docs/testing.md, "A starved host"):

- what holds on any host: the state machine, the protocol, the limits, and that the loop was never *held*
  (no gap between two ticks of ``HELD_S`` or more: a loop waiting on a dead router or a full disk waits
  for seconds, a starved one loses tens of milliseconds at a time);
- the control precision, which the virtual-time tests assert for every host, only for a loop that ran on
  time (``on_time``: at most 5 % of its ticks late and no stall of five periods); otherwise the test says,
  in a ``[starved]`` report line, which bound it did not judge and why.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

LATE_FRACTION_ON_TIME = 0.05
HELD_S = 1.0


class _Stats(Protocol):
    ticks: int
    late_ticks: int
    resyncs: int


@dataclass(frozen=True)
class Mark:
    """The loop's counters at one moment."""

    t_ns: int
    ticks: int
    late_ticks: int
    resyncs: int

    @classmethod
    def of(cls, stats: _Stats) -> Mark:
        return cls(time.monotonic_ns(), stats.ticks, stats.late_ticks, stats.resyncs)


@dataclass(frozen=True)
class Window:
    """The loop between two marks."""

    ticks: int
    late_ticks: int
    resyncs: int
    seconds: float

    @classmethod
    def between(cls, before: Mark, after: Mark) -> Window:
        return cls(
            after.ticks - before.ticks,
            after.late_ticks - before.late_ticks,
            after.resyncs - before.resyncs,
            (after.t_ns - before.t_ns) / 1e9,
        )

    @classmethod
    def of_run(cls, counts) -> Window:
        """A whole run, from the counters a process printed (``tvc run --json``, its ``stopped`` event)."""
        return cls(counts["ticks"], counts["late_ticks"], counts["resyncs"], 0.0)

    @classmethod
    def since(cls, before: Mark, stats: _Stats) -> Window:
        return cls.between(before, Mark.of(stats))

    @property
    def late_fraction(self) -> float:
        return self.late_ticks / max(self.ticks, 1)

    @property
    def on_time(self) -> bool:
        return self.late_fraction <= LATE_FRACTION_ON_TIME and self.resyncs == 0

    def describe(self) -> str:
        return f"{self.ticks} ticks, {100 * self.late_fraction:.1f} % late, {self.resyncs} resyncs"


def starved(what: str, window: Window) -> None:
    """Say that a precision bound was not judged because the loop did not run on time."""
    print(f"\n[starved] {what}: not judged, the loop ran {window.describe()} (on time: ≤ 5 % late, no resync)")


def longest_gap_s(stats, since_ns: int, until_ns: int | None = None) -> float:
    """The longest time between two ticks of a running service's loop (``tvc.service.loop.LoopStats``) in a
    window, the time since its last tick included: the loop's own record of its stalls."""
    until_ns = time.monotonic_ns() if until_ns is None else until_ns
    gaps = [gap for at, gap in list(stats.stalls) if since_ns <= at <= until_ns]
    return max([*gaps, until_ns - max(stats.last_tick_ns, since_ns)]) / 1e9


def assert_never_held(stats, since_ns: int, until_ns: int | None = None) -> None:
    """No gap of ``HELD_S`` between two ticks since ``since_ns``, and the loop ticked."""
    gap_s = longest_gap_s(stats, since_ns, until_ns)
    assert stats.last_tick_ns > since_ns, "the loop did not tick at all"
    assert gap_s < HELD_S, f"the loop was held for {gap_s:.3f} s"
