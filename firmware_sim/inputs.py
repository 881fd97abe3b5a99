"""The simulator's inputs beside the bus: a thrust profile and extra loads, parsed from their text forms. Pure.

Thrust profile, text form (``--thrust``): comma-separated points ``TIME:THRUST`` (seconds from the simulator's start, newtons);
a point is a step to THRUST at TIME, or, written ``TIME:THRUST:ramp``, the end of a linear ramp from the
previous point. Before the first point the plant keeps its configured thrust (``platform.thrust_n``), after
the last it holds the last value. ``0:0,2:100,4:200`` steps 0 → 100 → 200 N; ``0:200,3:200,4.5:0:ramp`` holds
200 N for 3 s, then ramps to 0 in 1.5 s.

Extra loads, text form (``--extra-load``, repeatable, combined into one ``ExtraLoads``, a later item replacing
the same component): ``lateral:FI:FJ`` (N at the duct's centre of pressure along the platform's i and j axes),
``coulomb:LEG:N`` and ``viscous:LEG:NSM`` (friction on leg 1, 2 or 3, in N and N·s/m).

Onset times (issue 25): an extra-load item ending in ``@T`` is laid over the plant's loads T seconds after the
simulator's start instead of at it (``lateral:-20:-15@12``, ``coulomb:2:35@8``); a thrust profile ending in
``@T`` starts T seconds after it (its times count from T: ``0:0,2:100@5`` is ``5:0,7:100``).
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass, replace
from functools import cached_property

from firmware_sim.plant import MAX_LOAD_N, ExtraLoads, ExtraLoadsError

EXTRA_LOAD_FORM = (
    "lateral:FI:FJ, coulomb:LEG:N or viscous:LEG:NSM (LEG 1..3, newtons, N·s/m >= 0), optionally @ONSET "
    "(seconds after the start >= 0, e.g. coulomb:2:35@8)"
)
THRUST_FORM = (
    "TIME:THRUST[:ramp],...[@ONSET] (seconds, newtons; times increasing; ONSET: seconds after the start the profile "
    "begins, >= 0), e.g. 0:0,2:100,4:200 or 0:200,3:200,4.5:0:ramp or 0:0,2:100@5"
)


class ThrustProfileError(ValueError):
    """A thrust profile that does not parse; the message names the expected form."""


@dataclass(frozen=True)
class ProfilePoint:
    time_s: float
    thrust_n: float
    ramp: bool = False  # reached by a linear ramp from the previous point (else a step at time_s)


@dataclass(frozen=True)
class ThrustProfile:
    points: tuple[ProfilePoint, ...]

    def __post_init__(self) -> None:
        if not self.points:
            raise ThrustProfileError(f"empty thrust profile: expected {THRUST_FORM}")
        if self.points[0].ramp:
            raise ThrustProfileError(f"the first point {self.points[0].time_s:g} s cannot be a ramp: expected {THRUST_FORM}")
        for p in self.points:
            if not (math.isfinite(p.time_s) and math.isfinite(p.thrust_n) and p.time_s >= 0.0):
                raise ThrustProfileError(f"point {p.time_s}:{p.thrust_n}: times >= 0 and finite numbers expected: {THRUST_FORM}")
            if abs(p.thrust_n) > MAX_LOAD_N:
                raise ThrustProfileError(f"point {p.time_s:g}:{p.thrust_n:g}: thrust beyond ±{MAX_LOAD_N:g} N: {THRUST_FORM}")
        times = [p.time_s for p in self.points]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ThrustProfileError(f"times must increase, got {times}: expected {THRUST_FORM}")

    @classmethod
    def parse(cls, text: str) -> ThrustProfile:
        text, onset_s = _onset(text, ThrustProfileError, THRUST_FORM)
        points = []
        for item in text.split(","):
            parts = [p.strip() for p in item.split(":")]
            if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2].lower() != "ramp"):
                raise ThrustProfileError(f"{item.strip()!r}: expected {THRUST_FORM}")
            try:
                points.append(ProfilePoint(float(parts[0]) + onset_s, float(parts[1]), len(parts) == 3))
            except ValueError:
                raise ThrustProfileError(f"{item.strip()!r}: not numbers; expected {THRUST_FORM}") from None
        return cls(tuple(points))

    def text(self) -> str:
        """The profile in its text form (what ``parse`` reads)."""
        return ",".join(f"{p.time_s:g}:{p.thrust_n:g}" + (":ramp" if p.ramp else "") for p in self.points)

    @cached_property
    def _times(self) -> list[float]:
        return [p.time_s for p in self.points]

    def thrust_at(self, t_s: float) -> float | None:
        """The thrust at ``t_s`` (N), None before the first point."""
        pts = self.points
        k = bisect.bisect_right(self._times, t_s)
        if k == 0:
            return None
        if k < len(pts) and pts[k].ramp:
            a, b = pts[k - 1], pts[k]
            return a.thrust_n + (b.thrust_n - a.thrust_n) * (t_s - a.time_s) / (b.time_s - a.time_s)
        return pts[k - 1].thrust_n


def _onset(text: str, error: type[ValueError], form: str) -> tuple[str, float]:
    """``ITEM@T`` → (ITEM, T); ``ITEM`` → (ITEM, 0). T must be a finite number of seconds >= 0."""
    item, at, onset = text.strip().partition("@")
    if not at:
        return item, 0.0
    try:
        onset_s = float(onset)
    except ValueError:
        raise error(f"{text.strip()!r}: onset {onset.strip()!r} is not a number of seconds; expected {form}") from None
    if not (math.isfinite(onset_s) and onset_s >= 0.0):
        raise error(f"{text.strip()!r}: onset {onset_s:g} s must be finite and >= 0; expected {form}")
    return item, onset_s


def extra_load_onset(text: str) -> tuple[str, float]:
    """An ``--extra-load`` item and its onset (s after the start; 0 without ``@T``); ExtraLoadsError names the form."""
    return _onset(text, ExtraLoadsError, EXTRA_LOAD_FORM)


def parse_extra_load(text: str, into: ExtraLoads | None = None) -> ExtraLoads:
    """One ``--extra-load`` item (without its onset) laid over ``into``; ExtraLoadsError names the expected form."""
    base = into or ExtraLoads()
    if "@" in text:
        raise ExtraLoadsError(f"{text!r}: an onset is not part of the load itself (extra_load_onset); expected {EXTRA_LOAD_FORM}")
    parts = [p.strip() for p in text.split(":")]
    try:
        kind = parts[0].lower()
        if kind == "lateral" and len(parts) == 3:
            return replace(base, lateral_n=(float(parts[1]), float(parts[2])))
        if kind in ("coulomb", "viscous") and len(parts) == 3:
            leg = int(parts[1]) - 1
            if not 0 <= leg <= 2:
                raise ValueError(f"leg {parts[1]}")
            values = list(base.coulomb_n if kind == "coulomb" else base.viscous_nsm)
            values[leg] = float(parts[2])
            three = (values[0], values[1], values[2])
            return replace(base, coulomb_n=three) if kind == "coulomb" else replace(base, viscous_nsm=three)
    except (ValueError, ExtraLoadsError) as exc:
        raise ExtraLoadsError(f"{text!r}: {exc}; expected {EXTRA_LOAD_FORM}") from None
    raise ExtraLoadsError(f"{text!r}: expected {EXTRA_LOAD_FORM}")


@dataclass(frozen=True)
class SimInputs:
    """What ``--thrust`` and ``--extra-load`` give a simulator at its start (``tvc sim``, ``tvc run --with-sim``)."""

    thrust: ThrustProfile | None = None
    extra: ExtraLoads | None = None  # at the start
    later: tuple[tuple[float, str], ...] = ()  # (onset s, item): laid over the plant's loads at that time, in order

    def text(self) -> str:
        """The inputs as the command-line options that give them (for the event log)."""
        items = [f"--thrust {self.thrust.text()}"] if self.thrust else []
        e = self.extra or ExtraLoads()
        if any(e.lateral_n):
            items.append(f"--extra-load lateral:{e.lateral_n[0]:g}:{e.lateral_n[1]:g}")
        for kind, values in (("coulomb", e.coulomb_n), ("viscous", e.viscous_nsm)):
            items += [f"--extra-load {kind}:{leg + 1}:{v:g}" for leg, v in enumerate(values) if v]
        items += [f"--extra-load {item}@{onset_s:g}" for onset_s, item in self.later]
        return " ".join(items)
