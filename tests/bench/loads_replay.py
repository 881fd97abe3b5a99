"""The load monitor's process replayed in one process (issue 23.2): `python3 -m tests.bench.loads_replay CMD`.

``record FILE``: flies a few trials in virtual time (the rig of tests/unit/control/test_fouling.py, the load monitor
in the step) and keeps every sample the service would send the monitor's process (``loads_worker.pack``), then feeds
them to ``loads_worker.feed`` as the process does and keeps what it made (``_Made``), all in FILE (a pickle).
``check FILE``: feeds the kept samples again and compares what this tree makes with the kept results: the same
findings at the same stamps, every float equal within 1e-9 relative (and says whether bit for bit).
``bench FILE``: the thread CPU time of the monitor's work per sample, per estimate and per test, and of encoding a
result for the pipe (``loads_worker.encode``; before it, the pickling ``Connection.send`` does), over the kept samples
(best of ``--repeats``), as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
import time
from dataclasses import fields, is_dataclass
from typing import Any

TRIALS = ("clean circle", "rope 20 N", "leg 1 Coulomb 30 N", "leg 2 viscous 200 N.s/m", "late ticks, rope 25 N", "tare")
# the trials replayed again with issue 25's detector (``fouling.ISSUE25``: the inertia a nuisance, Coulomb only on a
# reversal, the map gated), whose fits take other columns
ISSUE25_TRIALS = ("rope 20 N", "leg 1 Coulomb 30 N", "clean circle")
ISSUE25_NAME = " [ISSUE25]"


def _fly(name: str) -> tuple[Any, list[bytes]]:
    """One trial: (its config, the samples in order)."""
    import random

    from firmware_sim.plant import ExtraLoads
    from tests.support.loads import demo_thrust, fly
    from tests.support.response import duct_rig, mismatch
    from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle
    from tvc.control.tick import Requests
    from tvc.service.loads_worker import pack

    rig = duct_rig(monitor=True, sim=mismatch(1.0) if "Coulomb" in name or "clean" in name else mismatch(-1.0)).active()
    monitor = rig.monitor
    samples: list[bytes] = []
    tare = [False]
    push, do_tare = monitor.push, monitor.tare

    def pushed(now_ns: int, status: Any) -> bool:
        samples.append(pack(now_ns, status, tare[0]))
        tare[0] = False
        return push(now_ns, status)

    def tared() -> None:
        tare[0] = True
        do_tare()

    monitor.push, monitor.tare = pushed, tared
    w = 2 * math.pi * 0.75

    def sweep(axis: str) -> Any:
        def at(t_s: float) -> Setpoint:
            x = math.radians(12.0) * math.sin(w * t_s)
            return Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", x if axis == "alpha" else 0.0, x if axis == "beta" else 0.0)

        return at

    def circle(t_s: float) -> Setpoint:
        a, b = paper_circle(t_s)
        return Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.7 * a, 0.7 * b)

    t0 = rig.now_ns
    if name == "clean circle":
        fly(rig, 12.0, circle, demo_thrust, t0_ns=t0)
    elif name == "tare":
        rig.sim.set_thrust(0.0)
        fly(rig, 1.5, lambda t_s: rig.angle(0.0, 0.0), t0_ns=t0)
        rig.tick(rig.angle(0.0, 0.0), Requests(tare=True))
        fly(rig, 1.5, lambda t_s: rig.angle(0.0, 0.0), t0_ns=t0)
        fly(rig, 1.0, sweep("alpha"), t0_ns=t0)
        rig.tick(sweep("alpha")((rig.now_ns - t0) / 1e9), Requests(tare=True))  # while moving: it fails
        fly(rig, 2.0, sweep("alpha"), t0_ns=t0)
    elif name == "late ticks, rope 25 N":
        rnd = random.Random(7)
        end = rig.now_ns + int(10e9)
        while rig.now_ns < end:
            if rig.now_ns - t0 > 7e9:
                rig.sim.set_extra_loads(ExtraLoads(lateral_n=(25.0, 0.0)))
            rig.tick(sweep("alpha")((rig.now_ns - t0) / 1e9), periods=2 if rnd.random() < 0.01 else 1)
    else:
        extra, axis = {
            "rope 20 N": (ExtraLoads(lateral_n=(0.0, 20.0)), "alpha"),
            "leg 1 Coulomb 30 N": (ExtraLoads(coulomb_n=(30.0, 0.0, 0.0)), "alpha"),
            "leg 2 viscous 200 N.s/m": (ExtraLoads(viscous_nsm=(0.0, 200.0, 0.0)), "beta"),
        }[name]
        fly(rig, 8.0, sweep(axis), t0_ns=t0)
        rig.sim.set_extra_loads(extra)
        fly(rig, 2.0, sweep(axis), t0_ns=t0)
    return rig.cfg, samples


def _monitor(cfg: Any, issue25: bool) -> Any:
    from tvc.control.fouling import ISSUE25, LoadMonitor

    return LoadMonitor(cfg, ISSUE25 if issue25 else None)


def replay(cfg: Any, samples: list[bytes], issue25: bool = False) -> list[tuple[int, Any]]:
    """The samples into ``feed`` as the monitor's process does: (sample index, what it made) for each result."""
    from tvc.service.loads_worker import feed

    monitor, findings, made = _monitor(cfg, issue25), (), []
    for k, sample in enumerate(samples):
        m = feed(monitor, sample, findings)
        if m is not None:
            if m.findings is not None:
                findings = m.findings
            made.append((k, m))
    return made


def _compare(a: Any, b: Any, where: str, worst: list[float]) -> str | None:
    """None when equal (floats within 1e-9 relative); else where they differ. ``worst[0]``: the largest relative
    difference of a float seen."""
    if isinstance(a, float) and isinstance(b, float):
        if a == b or (math.isnan(a) and math.isnan(b)):
            return None
        rel = abs(a - b) / max(abs(a), abs(b))
        worst[0] = max(worst[0], rel)
        return None if rel <= 1e-9 else f"{where}: {a!r} != {b!r} (relative {rel:.1e})"
    if type(a) is not type(b):
        return f"{where}: {type(a).__name__} != {type(b).__name__}"
    if is_dataclass(a):
        for f in fields(a):
            if (d := _compare(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}", worst)) is not None:
                return d
        return None
    if isinstance(a, tuple):
        if len(a) != len(b):
            return f"{where}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if (d := _compare(x, y, f"{where}[{i}]", worst)) is not None:
                return d
        return None
    return None if a == b else f"{where}: {a!r} != {b!r}"


def _made_tuple(m: Any) -> tuple[Any, ...]:
    return (m.record, m.tare, m.error, m.findings)


def check(path: str) -> bool:
    with open(path, "rb") as f:
        kept = pickle.load(f)
    ok = True
    for name, (cfg, samples, golden) in kept.items():
        made = replay(cfg, samples, name.endswith(ISSUE25_NAME))
        worst = [0.0]
        diff = None
        if [k for k, _ in made] != [k for k, _ in golden]:
            diff = "the results came at other samples"
        else:
            for (k, m), (_, g) in zip(made, golden, strict=True):
                if (diff := _compare(_made_tuple(m), _made_tuple(g), f"sample {k}", worst)) is not None:
                    break
        findings = {f for _, m in golden if m.findings for f in m.findings}
        state = "DIFFERS: " + diff if diff else ("bit for bit" if worst[0] == 0.0 else f"within {worst[0]:.1e} relative")
        print(f"{name}: {len(samples)} samples, {len(made)} results, findings {sorted(str(f.kind) for f in findings)}: {state}")
        ok = ok and diff is None
    return ok


def _timed(cfg: Any, samples: list[bytes], spent: dict[str, float], n: dict[str, int]) -> None:
    """One trial's samples into ``feed``, each part's thread CPU added to ``spent`` (and counted in ``n``)."""
    from tvc.service import loads_worker
    from tvc.service.loads_worker import feed

    if hasattr(loads_worker, "encode"):
        encode = loads_worker.encode
    else:  # a tree before it: ``Connection.send``'s pickling
        from multiprocessing.reduction import ForkingPickler

        def encode(made: Any, findings: Any) -> Any:
            return ForkingPickler.dumps(made)

    monitor = _monitor(cfg, False)
    step, push = monitor.step, monitor.push

    def timed_step() -> Any:
        kind = "test" if monitor.pending else "estimate"
        t = time.thread_time()
        r = step()
        spent[kind] += time.thread_time() - t
        n[kind] += 1
        return r

    def timed_push(now_ns: int, status: Any) -> bool:
        t = time.thread_time()
        r = push(now_ns, status)
        spent["push"] += time.thread_time() - t
        n["push"] += 1
        return r

    monitor.step, monitor.push = timed_step, timed_push  # type: ignore[method-assign]
    findings: tuple[Any, ...] = ()
    for sample in samples:
        t = time.thread_time()
        m = feed(monitor, sample, findings)
        spent["feed"] += time.thread_time() - t
        n["feed"] += 1
        if m is not None:
            t = time.thread_time()
            encode(m, findings)
            spent["send"] += time.thread_time() - t
            n["send"] += 1
            if m.findings is not None:
                findings = m.findings


def bench(path: str, repeats: int) -> dict[str, Any]:
    """Thread CPU per sample, per estimate and per test over all the kept trials (best of ``repeats``)."""
    from tvc.service.loads_worker import _SAMPLE

    with open(path, "rb") as f:
        kept = pickle.load(f)
    best: dict[str, float] = {}
    counts: dict[str, int] = {}
    for _ in range(repeats):
        spent = dict.fromkeys(("feed", "estimate", "test", "push", "send"), 0.0)
        counts = dict.fromkeys(spent, 0)
        for name, (cfg, samples, _) in kept.items():
            if not name.endswith(ISSUE25_NAME):  # the service's detector only
                _timed(cfg, samples, spent, counts)
        for k, v in spent.items():
            best[k] = min(best.get(k, math.inf), v)
    total_s = sum(len(s) for name, (_, s, _) in kept.items() if not name.endswith(ISSUE25_NAME)) / 200.0
    out: dict[str, Any] = {f"{k}_us": round(1e6 * best[k] / max(1, counts[k]), 1) for k in best}
    out["counts"] = counts
    out["sample_bytes"] = _SAMPLE.size
    # the monitor's process at 200 Hz: its CPU share of a core for the samples' flight time (feed, results encoded)
    out["share_of_a_core"] = round((best["feed"] + best["send"]) / total_s, 4)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m tests.bench.loads_replay", description=__doc__.split("\n")[0])
    ap.add_argument("command", choices=("record", "check", "bench"))
    ap.add_argument("file")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    if a.command == "record":
        kept = {}
        for name in TRIALS:
            cfg, samples = _fly(name)
            kept[name] = (cfg, samples, replay(cfg, samples))
            if name in ISSUE25_TRIALS:
                kept[name + ISSUE25_NAME] = (cfg, samples, replay(cfg, samples, True))
        with open(a.file, "wb") as f:
            pickle.dump(kept, f)
        return 0
    if a.command == "check":
        return 0 if check(a.file) else 1
    print(json.dumps(bench(a.file, a.repeats)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
