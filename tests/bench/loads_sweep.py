"""Issue 25's randomized load suite: `python3 -m tests.bench.loads_sweep [--trials 240] [--clean-minutes 10]` prints JSON.

Seeded trials in virtual time through the rig (the shipped ``Driver.step`` with the load monitor in it): a rope
(20-60 N, any direction of the circle), a Coulomb friction (30-80 N) or a viscous one (200-600 N·s/m, on a
trajectory that moves the leg at 40 mm/s or more) on a random leg, caught at a random time (5-10 s into the
flight) while the thruster flies a circle, a sweep along a random direction, steps or a hold (a rope only: a leg
that does not move shows no friction) about a random pose, with issue 16.2's wrong model at either corner (±)
and a random constant thrust. Each trial's detection time is from the load's onset to the tick that raised the
right finding (the duct, or the right leg); a first finding of another kind or leg is a misattribution, none in
3 s a miss, anything found before the onset a false finding. The clean flights fly the same trajectories (a new
one every 10 s) with the demo's thrust steps for ``--clean-minutes`` at each corner and report their largest
statistic against the alarm level.

``trial(seed)`` and ``clean(sign, minutes)`` are what tests/unit/control/test_loads_random.py runs on a subset.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import random
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from tests.bench.run import in_project_venv, reexec_in_project_venv

KINDS = ("rope", "coulomb", "viscous")
TRAJECTORIES = ("circle", "sweep", "steps", "hold")
MISS_S = 3.0  # none missed for longer than this
GOAL_S = 1.0
RATE_HZ = 200.0


@dataclass(frozen=True)
class Trial:
    seed: int
    kind: str
    leg: int | None  # 0-2 for friction, None for the rope
    size: float  # N (rope, Coulomb) or N·s/m (viscous)
    direction_deg: float  # the rope's direction in the platform's (i, j) plane
    trajectory: str
    centre_deg: tuple[float, float]
    amplitude_deg: float
    freq_hz: float
    heading_deg: float  # a sweep's direction
    onset_s: float
    sign: float  # the mismatch corner
    thrust_n: float
    leg_speed_mm_s: float  # the leg's peak speed along the trajectory (friction trials), from the inverse kinematics


def path(t: Trial | None, kind: str, rnd: random.Random) -> Callable[[float], tuple[float, float]]:
    """A trajectory (α, β) in rad as a function of time, drawn from ``rnd``; ``t`` gives its parameters if not None."""
    cx, cy = (math.radians(c) for c in t.centre_deg) if t else (0.0, 0.0)
    a = math.radians(t.amplitude_deg) if t else 0.0
    w = 2 * math.pi * (t.freq_hz if t else 0.0)
    h = math.radians(t.heading_deg) if t else 0.0
    if kind == "circle":
        return lambda s: (cx + a * math.cos(w * s), cy + a * math.sin(w * s))
    if kind == "sweep":
        return lambda s: (cx + a * math.sin(w * s) * math.cos(h), cy + a * math.sin(w * s) * math.sin(h))
    if kind == "steps":
        period = 1.0 / max(t.freq_hz if t else 1.0, 1e-3)
        seq = random.Random(t.seed if t else 0)
        targets = [(cx + a * seq.uniform(-1, 1), cy + a * seq.uniform(-1, 1)) for _ in range(200)]
        return lambda s: targets[int(s / period) % len(targets)]
    return lambda s: (cx, cy)


def _peak_leg_speed(cfg, t: Trial, leg: int) -> float:
    """The leg's peak speed (mm/s) along the trajectory's first 3 s after the onset, by inverse kinematics (steps: the
    limiter's 60°/s, approximated by the step's size over its time at that rate)."""
    from tvc.mechanism.kinematics import Kinematics

    kin = Kinematics(cfg.geometry)
    f = path(t, t.trajectory, random.Random(0))
    dt = 0.01
    if t.trajectory == "steps":
        speeds = []
        for k in range(int(3.0 * t.freq_hz) + 1):
            s0 = t.onset_s + k / t.freq_hz
            p0, p1 = f(s0 - 1e-6), f(s0 + 1e-6)
            d = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
            if d < 1e-6:
                continue
            l0, l1 = kin.legs(*p0)[leg], kin.legs(*p1)[leg]
            speeds.append(abs(l1 - l0) / (d / math.radians(60.0)))
        return max(speeds, default=0.0)
    lengths = [kin.legs(*f(t.onset_s + k * dt))[leg] for k in range(301)]
    return max(abs(b - a) / dt for a, b in itertools.pairwise(lengths))


def draw(seed: int) -> Trial:
    """Trial ``seed``: its load, trajectory, pose, onset and mismatch corner, drawn until they are a fair case (a
    friction on a leg that moves: ≥ 40 mm/s for viscous, ≥ 20 mm/s and reversing for Coulomb)."""
    from tvc.config import load_config

    cfg = load_config()
    rnd = random.Random(seed)
    kind = KINDS[seed % 3]
    sign = 1.0 if (seed // 3) % 2 == 0 else -1.0
    while True:
        leg = None if kind == "rope" else rnd.randrange(3)
        size = {"rope": rnd.uniform(20, 60), "coulomb": rnd.uniform(30, 80), "viscous": rnd.uniform(200, 600)}[kind]
        trajectory = rnd.choice(TRAJECTORIES if kind == "rope" else TRAJECTORIES[:3])
        r, phi = rnd.uniform(0.0, 6.0), rnd.uniform(0, 2 * math.pi)
        amplitude = rnd.uniform(6.0, 12.0) if trajectory != "hold" else 0.0
        # within the limiter (60°/s, 300°/s²) with some room: speed a·ω ≤ 50°/s, acceleration a·ω² ≤ 4 rad/s²
        w_max = min(math.radians(50.0) / max(math.radians(amplitude), 1e-6), math.sqrt(4.0 / max(math.radians(amplitude), 1e-6)))
        freq = rnd.uniform(0.3, min(0.9, w_max / (2 * math.pi))) if trajectory in ("circle", "sweep") else rnd.uniform(0.8, 1.6)
        t = Trial(
            seed,
            kind,
            leg,
            size,
            rnd.uniform(0.0, 360.0),
            trajectory,
            (r * math.cos(phi), r * math.sin(phi)),
            amplitude,
            freq,
            rnd.uniform(0.0, 180.0),
            rnd.uniform(5.0, 10.0),
            sign,
            rnd.uniform(60.0, 200.0),
            0.0,
        )
        if leg is None:
            return t
        speed = _peak_leg_speed(cfg, t, leg)
        if speed >= (40.0 if kind == "viscous" else 20.0):
            return Trial(**{**t.__dict__, "leg_speed_mm_s": round(speed, 1)})


def _extra(t: Trial):
    from firmware_sim.plant import ExtraLoads

    if t.kind == "rope":
        d = math.radians(t.direction_deg)
        return ExtraLoads(lateral_n=(t.size * math.cos(d), t.size * math.sin(d)))
    three = tuple(t.size if i == t.leg else 0.0 for i in range(3))
    return ExtraLoads(coulomb_n=three) if t.kind == "coulomb" else ExtraLoads(viscous_nsm=three)


DETECTOR = "default"  # or "issue25", "change": tvc.control.fouling.ISSUE25, CHANGE (``--detector``)


def _rig(sign: float, record: list | None):
    from tests.support.response import duct_rig, mismatch
    from tvc.control.fouling import CHANGE, ISSUE25, FoulingDetector

    rig = duct_rig(monitor=True, sim=mismatch(sign)).active()
    if DETECTOR != "default":
        rig.monitor.detector = FoulingDetector({"issue25": ISSUE25, "change": CHANGE}[DETECTOR])
    if record is not None:  # the estimates the detector is given, with the time it is given them (for replays)
        det = rig.monitor.detector
        update = det.update

        def logged(est):
            record.append((rig.now_ns, est))
            return update(est)

        det.update = logged
    return rig


def _load_events(out):
    from tvc.control.status import FaultRaised
    from tvc.faults import FaultKind

    return [e for e in out.events if isinstance(e, FaultRaised) and e.kind in (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)]


def trial(seed: int, record: list | None = None) -> dict:
    """One trial through the rig; the result as a JSON-able dict (``detect_s`` None: missed in ``MISS_S`` + 0.5 s)."""
    from tvc.control.setpoint import Setpoint, SetpointMode
    from tvc.faults import FaultKind

    t = draw(seed)
    rig = _rig(t.sign, record)
    rig.sim.set_thrust(t.thrust_n)
    f = path(t, t.trajectory, random.Random(seed))
    t0 = rig.now_ns
    onset_ns = t0 + int(t.onset_s * 1e9)
    end_ns = onset_ns + int((MISS_S + 0.5) * 1e9)
    false, first, detect_s, max_before = [], None, None, 0.0
    loaded = False
    while rig.now_ns < end_ns:
        if not loaded and rig.now_ns >= onset_ns:
            rig.sim.set_extra_loads(_extra(t))
            loaded, onset_ns = True, rig.now_ns
        a, b = f((rig.now_ns - t0) / 1e9)
        out = rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", a, b))
        if out.loads is not None and not loaded:
            max_before = max(max_before, out.loads.duct_score, *out.loads.leg_scores)
        for e in _load_events(out):
            if not loaded:
                false.append((e.kind.value, e.leg))
                continue
            right = (
                (e.kind == FaultKind.DUCT_FOULING) if t.kind == "rope" else (e.kind == FaultKind.LEG_FRICTION and e.leg == t.leg)
            )
            if first is None:
                first = (e.kind.value, e.leg, right)
            if right and detect_s is None:
                detect_s = (rig.now_ns - onset_ns) / 1e9
        if detect_s is not None:
            break
    return {
        **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in t.__dict__.items()},
        "detect_s": None if detect_s is None else round(detect_s, 3),
        "first": first,
        "false": false,
        "max_statistic_before": round(max_before, 2),
        "onset_ns": onset_ns,
    }


def clean(sign: float, minutes: float, seed: int = 0, record: list | None = None) -> dict:
    """Clean flight: the trials' trajectories (a new one every 10 s) and the demo's thrust steps, no load."""
    import numpy as np

    from tests.support.loads import demo_thrust
    from tvc.control.setpoint import Setpoint, SetpointMode

    start = time.process_time()
    rig = _rig(sign, record)
    t0 = rig.now_ns
    false: set = set()
    stats: list[tuple[float, ...]] = []
    n = 0
    while (rig.now_ns - t0) / 1e9 < minutes * 60.0:
        t = draw(seed * 1000 + n)
        f = path(t, t.trajectory, random.Random(t.seed))
        seg0, n = rig.now_ns, n + 1
        while rig.now_ns < seg0 + 10 * 10**9:
            rig.sim.set_thrust(demo_thrust((rig.now_ns - t0) / 1e9))
            a, b = f((rig.now_ns - seg0) / 1e9)
            out = rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", a, b))
            false |= {(e.kind.value, e.leg) for e in _load_events(out)}
            if out.loads is not None:
                stats.append((*out.loads.leg_scores, out.loads.duct_score))
        rig.outputs.clear()
        rig.loads.clear()
    s = np.array(stats)
    level = float(rig.monitor.detector.threshold)
    return {
        "mismatch": f"{sign:+.0f}",
        "virtual_s": round((rig.now_ns - t0) / 1e9, 1),
        "false_findings": sorted(false, key=str),
        "estimates": len(s),
        "largest_statistic_legs": s[:, :3].max(axis=0).round(2).tolist(),
        "largest_statistic_duct": round(float(s[:, 3].max()), 2),
        "alarm_level": round(level, 2),
        "largest_over_level": round(float(s.max()) / level, 3),
        "cpu_s": round(time.process_time() - start, 1),
    }


def meets_goals(s: dict, cleans: list[dict]) -> bool:
    """Issue 25.1's goals: 95 % within 1 s, none missed for 3 s, no false finding, clean flights at most 0.6 of the level."""
    return (
        s["fraction_within_1s"] >= 0.95
        and not s["missed_3s"]
        and not s["false_before_onset"]
        and all(not c["false_findings"] and (c["largest_over_level"] or 0.0) <= 0.6 for c in cleans)
    )


def summary(results: list[dict]) -> dict:
    """The distribution of detection times, the misses and misattributions, the goals met or not."""
    import numpy as np

    n = len(results)
    found = [r["detect_s"] for r in results if r["detect_s"] is not None]
    d = np.array(found) if found else np.array([math.inf])
    missed = [r["seed"] for r in results if r["detect_s"] is None or r["detect_s"] > MISS_S]
    misattributed = [r["seed"] for r in results if r["first"] is not None and not r["first"][2]]
    false = [r["seed"] for r in results if r["false"]]
    within = sum(1 for r in results if r["detect_s"] is not None and r["detect_s"] <= GOAL_S and r["first"][2])
    by_kind = {}
    for k in KINDS:
        sub = [r["detect_s"] for r in results if r["kind"] == k]
        ok = [x for x in sub if x is not None]
        by_kind[k] = {
            "trials": len(sub),
            "within_1s": sum(1 for x in ok if x <= GOAL_S),
            "median_s": round(float(np.median(ok)), 3) if ok else None,
            "max_s": round(max(ok), 3) if ok else None,
            "missed": len(sub) - len(ok),
        }
    return {
        "trials": n,
        "found_and_attributed_within_1s": within,
        "fraction_within_1s": round(within / n, 3) if n else 0.0,
        "detect_s_percentiles": {p: round(float(np.percentile(d, p)), 3) for p in (5, 25, 50, 75, 90, 95, 99)},
        "detect_s_max": round(float(d.max()), 3),
        "missed_3s": missed,
        "misattributed": misattributed,
        "false_before_onset": false,
        "by_kind": by_kind,
        "largest_statistic_before_onset": max((r["max_statistic_before"] for r in results), default=0.0),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=240)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--clean-minutes", type=float, default=10.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="every trial's result too")
    ap.add_argument("--progress", action="store_true", help="each trial's result on stderr as it is done")
    ap.add_argument("--detector", choices=("default", "issue25", "change"), default="default")
    args = ap.parse_args()
    if not in_project_venv():
        reexec_in_project_venv("tests.bench.loads_sweep")
    global DETECTOR
    DETECTOR = args.detector
    start = time.time()
    seeds = range(args.first_seed, args.first_seed + args.trials)
    with ProcessPoolExecutor(args.jobs) as pool:
        cleans = [pool.submit(clean, s, args.clean_minutes) for s in (1.0, -1.0)] if args.clean_minutes > 0 else []
        results = []
        for r in pool.map(trial, seeds, chunksize=4):
            results.append(r)
            if args.progress:
                print(json.dumps(r), file=sys.stderr, flush=True)
        clean_runs = [c.result() for c in cleans]
    out = {"summary": summary(results), "clean": clean_runs, "wall_s": round(time.time() - start, 1)}
    if args.full:
        out["results"] = results
    print(json.dumps(out, indent=1))
    ok = meets_goals(out["summary"], clean_runs)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
