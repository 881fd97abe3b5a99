"""``tvc commission``: the load monitor's reference, recorded on a sweep of the workspace (issue 25.3).

The service flies its own commissioning flight (``SweepSource``, played locally; MAVLink is off, so no autopilot
setpoint interferes) with the load monitor on and its residual map empty: a hold at neutral, a raster of rows
across the tilt plane (α from −reach to +reach, β stepped by ``step_deg`` between rows, at ``speed_deg_s``), the
same raster in columns with ``passes`` 2, and back to neutral. Where the reachable set is smaller than the
raster, the limiter's clamp flies its edge. The map learns what the model gets wrong at each pose it flies
(``tvc.control.fouling.ResidualMap``); at the end it is written with the configuration it was made with
(``tvc.io.residual_file``), beside the parameters, and the service loads it at its next start. The duct must be
clean and nothing caught on the legs while it flies: what is there is learned as normal. A finding during the
flight (unless accepted), or a map that learned nothing, writes no file (exit 1).
"""

from __future__ import annotations

import datetime
import itertools
import math
import time
from dataclasses import dataclass, replace
from typing import Any

from tvc.config import Config
from tvc.control.fouling import REFERENCE_WEIGHT, ResidualMapState, monitor_settings
from tvc.control.setpoint import ScriptedSource, ScriptStep, Setpoint, SetpointMode
from tvc.control.status import LoadsRecord
from tvc.io import residual_file

SETTLE_S = 2.0  # the hold at neutral before the sweep: the service becomes active meanwhile


class SweepSource(ScriptedSource):
    """The commissioning flight: straight lines at ``speed_deg_s`` through the raster's waypoints (deg)."""

    def __init__(
        self, reach_deg: float = 21.0, step_deg: float = 3.0, speed_deg_s: float = 10.0, passes: int = 2, hold_s: float = SETTLE_S
    ) -> None:
        if not (0.0 < step_deg <= reach_deg and speed_deg_s > 0.0 and passes in (1, 2) and hold_s >= 0.0):
            raise ValueError("a sweep needs 0 < step_deg <= reach_deg, speed_deg_s > 0, passes 1 or 2, hold_s >= 0")
        self.reach_deg, self.step_deg, self.speed_deg_s, self.passes = reach_deg, step_deg, speed_deg_s, passes
        rows = [-reach_deg + k * step_deg for k in range(round(2 * reach_deg / step_deg) + 1)]
        points: list[tuple[float, float]] = [(0.0, 0.0)]
        for k, b in enumerate(rows):
            ends = (-reach_deg, reach_deg) if k % 2 == 0 else (reach_deg, -reach_deg)
            points += [(ends[0], b), (ends[1], b)]
        if passes == 2:
            for k, a in enumerate(rows):
                ends = (-reach_deg, reach_deg) if k % 2 == 0 else (reach_deg, -reach_deg)
                points += [(a, ends[0]), (a, ends[1])]
        points.append((0.0, 0.0))
        self.times_s = [hold_s]
        for (a0, b0), (a1, b1) in itertools.pairwise(points):
            self.times_s.append(self.times_s[-1] + math.hypot(a1 - a0, b1 - b0) / speed_deg_s)
        self.points = points
        super().__init__(
            [
                ScriptStep(hold_s, "hold", 0.0, 0.0, "neutral"),
                ScriptStep(self.times_s[-1], "sweep", 0.0, 0.0, "sweep"),
                ScriptStep(self.times_s[-1] + hold_s, "hold", 0.0, 0.0, "neutral"),
            ]
        )

    def tilt_deg(self, t_s: float) -> tuple[float, float]:
        """Where the sweep is at ``t_s`` (deg)."""
        if t_s <= self.times_s[0] or t_s >= self.times_s[-1]:
            return 0.0, 0.0
        k = next(i for i in range(1, len(self.times_s)) if t_s < self.times_s[i])
        t0, t1 = self.times_s[k - 1], self.times_s[k]
        f = (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0
        (a0, b0), (a1, b1) = self.points[k - 1], self.points[k]
        return a0 + f * (a1 - a0), b0 + f * (b1 - b0)

    def at(self, t_s: float, now_ns: int) -> Setpoint | None:
        if t_s >= self.duration_s:
            return None
        a, b = self.tilt_deg(t_s)
        return Setpoint(SetpointMode.ANGLE, now_ns, self.origin, math.radians(a), math.radians(b))

    def describe(self) -> str:
        return (
            f"raster ±{self.reach_deg:g}° every {self.step_deg:g}° at {self.speed_deg_s:g}°/s, "
            f"{'rows and columns' if self.passes == 2 else 'rows'}, {self.duration_s:.1f} s"
        )


@dataclass(frozen=True)
class Outcome:
    """What a commissioning flight made (``tvc commission --json``)."""

    written: bool
    path: str
    reason: str  # why no file was written ("" when written)
    config_hash: str
    estimates: int
    findings: tuple[str, ...]  # load findings raised during the flight (none expected)
    nodes_learned: int
    nodes_frozen: int
    flight: str
    duration_s: float
    ticks: int = 0  # the service's loop during the flight
    late_ticks: int = 0


class FlightLog:
    """A load sink of the service: the estimates made during the flight and the findings among them."""

    def __init__(self) -> None:
        self.estimates = 0
        self.findings: set[str] = set()

    def __call__(self, record: LoadsRecord, stamp_ns: int) -> None:
        self.estimates += 1
        self.findings |= {f.kind.value if f.leg is None else f"{f.kind.value} (leg {f.leg + 1})" for f in record.findings}


def outcome(
    cfg: Config,
    state: ResidualMapState | None,
    flight: FlightLog,
    source: SweepSource,
    with_sim: bool,
    duration_s: float,
    problem: str = "",
    accept_findings: bool = False,
) -> Outcome:
    """Write the file if the flight was clean (or ``accept_findings``) and the map learned (``problem``: the service's
    own reason not to)."""
    path = residual_file.reference_path(cfg)
    learned = 0 if state is None else sum(1 for w in state.weight if w > 0.0)
    frozen = 0 if state is None else sum(1 for w in state.weight if w >= REFERENCE_WEIGHT)
    reason = problem
    if not reason and flight.findings and not accept_findings:
        reason = f"the monitor found {', '.join(sorted(flight.findings))} during the flight: clear it and commission again"
    if not reason and (state is None or frozen == 0):
        reason = "the map learned no pose (was the service active? the load monitor on?)"
    found = tuple(sorted(flight.findings))
    if reason or state is None:
        return Outcome(False, str(path), reason, "", flight.estimates, found, learned, frozen, source.describe(), duration_s)
    made = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    info = residual_file.Commissioning(made, source.describe(), with_sim, round(duration_s, 3), flight.estimates, learned, frozen)
    record = residual_file.make(cfg, monitor_settings(cfg), state, info)
    residual_file.write(path, record)
    flown = source.describe()
    return Outcome(True, str(path), "", record.config_hash, flight.estimates, found, learned, frozen, flown, duration_s)


def commission(cfg: Config, source: SweepSource, accept_findings: bool = False, **build_args: Any) -> Outcome:
    """Fly ``source`` with the service ``tvc.service.app.build`` makes (``build_args``: the simulator, the bus, the
    recording) and record its monitor's map. The load monitor is on, MAVLink off, the old reference not loaded.
    ``accept_findings``: write the map even if the monitor found something during the flight (a false finding on a
    starved host; the map learned nothing while it lasted)."""
    from msgspec import structs

    from tvc.service.app import build

    cfg = structs.replace(
        cfg, control=structs.replace(cfg.control, load_monitor=True), mavlink=structs.replace(cfg.mavlink, enabled=False)
    )
    built = build(cfg, script=source, mavlink=None, residual_reference=False, **build_args)
    service = built.service
    if service.loads_worker is not None:
        service.loads_worker.keep_final_map = True
    flight = FlightLog()
    service.load_sinks.append(flight)
    start = time.monotonic()
    state: ResidualMapState | None = None
    problem = ""
    try:
        rc = service.run(source.duration_s)
        if rc != 0:
            problem = f"the service ended with exit status {rc}"
        if service.loads is not None:
            state = service.loads.detector.map.export()
        elif service.loads_worker is not None:
            state = service.loads_worker.final_map
            if state is None:
                problem = problem or "the load monitor's process sent no map at its end"
    finally:
        built.close()
    with_sim = bool(build_args.get("with_sim"))
    made = outcome(cfg, state, flight, source, with_sim, time.monotonic() - start, problem, accept_findings)
    return replace(made, ticks=service.stats.ticks, late_ticks=service.stats.late_ticks)
