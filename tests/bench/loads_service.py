"""Issue 25.2's service runs: `python3 -m tests.bench.loads_service [--quick] [--trials N] [--clean-s S]` prints JSON.

Each trial of ``tests.bench.loads_sweep`` (its seeded draw: the load, its size and direction or leg, the trajectory,
the pose, the onset, the mismatch corner, the thrust) is flown by ``tvc run --with-sim`` at 200 Hz as a process of
its own, as a user runs it: the load monitor on (in its own process, the default), the plant off the model
(``[sim.mismatch]``, issue 16.2's corner), the load laid on by ``--extra-load ITEM@T`` and the thrust by
``--thrust``, the trajectory flown over MAVLink (GIMBAL_DEVICE_SET_ATTITUDE at 50 Hz from this process's scripted
autopilot, ``tvc.tools.demo_autopilot``). Times are the simulator's own: the onset is the instant its clock laid
the load on (its ``extra_load_applied`` event, as a monotonic instant), a detection the service's ``fault`` event
for the right kind (the duct for a rope, the right leg for a friction); a finding before the onset is a false one,
a first finding of another kind or leg a misattribution, none within 3 s a miss. The clean runs fly the trials'
trajectories (a new one every 10 s) with the demo's thrust steps and no load, at each corner, and report their
findings and largest statistic (from the run's MCAP ``/tvc/loads``) against the alarm level. Every run reports
its late ticks and the estimates left out of the judgment for them (``LoadsRecord.left_out``). The runs are one
after another (one service at a time).

Not in the default test run (a benchmark). ``--quick``: 6 trials and 60 s of clean flight at each corner (about
4 minutes here); the default: 24 trials and 180 s at each corner.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from tests.bench.loads_sweep import GOAL_S, MISS_S, RATE_HZ, Trial, draw, meets_goals, path, summary
from tests.bench.run import in_project_venv, reexec_in_project_venv
from tests.support.processes import free_port

START_S = 3.0  # the onset comes this long plus the trial's onset after the simulator's start (the service active,
# the autopilot's discovery done, the monitor's process up)
FIRST_SEED = 0
LOAD_KINDS = ("duct_fouling", "leg_friction")


def _config(tmp: Path, sign: float, port: int) -> Path:
    """The rig's conditions (``tests.support.response.duct_rig`` and ``mismatch``) as a TOML file for ``tvc run``."""
    bias = [6.0 * sign, -4.0, 3.0]
    text = f"""
[control]
rate_hz = {RATE_HZ}
load_monitor = true
[environment]
flow_speed_ms = 2.5
[actuator]
buoyancy_mode = "displacement"
[mavlink]
connection = "udpin:127.0.0.1:{port}"
state_dir = "{tmp / "state"}"
[telemetry]
zenoh_enabled = false
record = true
record_dir = "{tmp / "rec"}"
[sim.mismatch]
mass_scale = {1 + 0.2 * sign}
inertia_scale = {1 + 0.2 * sign}
buoyancy_scale = {1 + 0.1 * sign}
duct_lift_scale = {1 + 0.3 * sign}
duct_drag_scale = {1 + 0.3 * sign}
duct_moment_scale = {1 + 0.3 * sign}
force_bias_n = {bias}
force_noise_n = 2.0
"""
    cfg = tmp / "tvc.toml"
    cfg.write_text(text)
    return cfg


def _item(t: Trial) -> str:
    """The trial's load as an ``--extra-load`` item (legs 1-3 on the command line)."""
    if t.kind == "rope":
        d = math.radians(t.direction_deg)
        return f"lateral:{t.size * math.cos(d):.3f}:{t.size * math.sin(d):.3f}"
    return f"{t.kind}:{(t.leg or 0) + 1}:{t.size:.3f}"


def _source(motion: Callable[[float], tuple[float, float]], duration_s: float):
    """A ScriptedSource the demo's autopilot flies: ``motion(t)`` (rad) from its first setpoint on."""
    from tvc.control.setpoint import ScriptedSource, ScriptStep, Setpoint, SetpointMode

    class Motion(ScriptedSource):
        def at(self, t_s: float, now_ns: int) -> Setpoint | None:
            a, b = motion(t_s)
            return Setpoint(SetpointMode.ANGLE, now_ns, self.origin, a, b)

    return Motion([ScriptStep(duration_s, "motion")])


def _fly(sign: float, duration_s: float, motion, options: list[str]) -> dict:
    """One ``tvc run --with-sim`` process flown by ``motion`` over MAVLink: its events, summary and loads records."""
    from tvc.io.recorder import read
    from tvc.tools.demo_autopilot import ScriptedAutopilot

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        port = free_port()
        cfg = _config(tmp, sign, port)
        argv = [sys.executable, "-m", "tvc", "run", "--config", str(cfg), "--with-sim", "--duration-s", f"{duration_s:.3f}"]
        argv.append("--json")
        err = (tmp / "stderr").open("w")
        proc = subprocess.Popen([*argv, *options], stdout=subprocess.PIPE, stderr=err, text=True, cwd=tmp)
        pilot = ScriptedAutopilot(port, _source(motion, duration_s + 5.0)).start()
        try:
            stdout, _ = proc.communicate(timeout=duration_s + 60.0)
        finally:
            pilot.stop()
            err.close()
        events = [json.loads(ln) for ln in (tmp / "stderr").read_text().splitlines() if ln.startswith("{")]
        lines = [ln for ln in stdout.splitlines() if ln.strip()]
        run = json.loads(lines[-1]) if lines else {"exit": proc.returncode, "error": "no summary"}
        files = sorted((tmp / "rec").glob("*.mcap"))
        loads = [p for _, p in read(files).messages.get("/tvc/loads", [])] if files else []
    return {"events": events, "run": run, "loads": loads}


def _findings(events: list[dict]) -> list[tuple[float, str, int | None]]:
    return [(e["t_mono_s"], e["kind"], e.get("leg")) for e in events if e.get("event") == "fault" and e.get("kind") in LOAD_KINDS]


def _sim_start_s(events: list[dict]) -> float | None:
    """About the simulator's start, as a monotonic instant: its ``sim_inputs`` event, logged as it was built."""
    return next((e["t_mono_s"] for e in events if e.get("event") == "sim_inputs"), None)


def trial(seed: int) -> dict:
    t = draw(seed)
    f = path(t, t.trajectory, random.Random(seed))
    onset_s = START_S + t.onset_s
    duration = onset_s + MISS_S + 0.5
    got = _fly(t.sign, duration, f, ["--thrust", f"0:{t.thrust_n:.1f}", "--extra-load", f"{_item(t)}@{onset_s:.3f}"])
    applied = [e for e in got["events"] if e.get("event") == "extra_load_applied"]
    onset = applied[0]["onset_mono_ns"] / 1e9 if applied else math.inf
    found = _findings(got["events"])
    false = [(k, leg, round(at - onset, 2)) for at, k, leg in found if at < onset]  # (kind, leg, s before the onset)
    after = [(at, k, leg) for at, k, leg in found if at >= onset]
    first, detect_s = None, None
    for at, k, leg in after:
        right = k == "duct_fouling" if t.kind == "rope" else (k == "leg_friction" and leg == t.leg)
        if first is None:
            first = (k, leg, right)
        if right and detect_s is None:
            detect_s = at - onset
    before = [r for r in got["loads"] if r["estimate_ns"] / 1e9 < onset]
    run = got["run"]
    active = [e["t_mono_s"] for e in got["events"] if e.get("event") == "state" and e.get("state") == "active"]
    return {
        "active_before_onset_s": round(onset - active[0], 2) if active else None,
        **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in t.__dict__.items()},
        "detect_s": None if detect_s is None or detect_s > MISS_S + 0.5 else round(detect_s, 3),
        "first": first,
        "false": false,
        "onset_applied": bool(applied),
        "max_statistic_before": round(max((max(r["duct_score"], *r["leg_scores"]) for r in before), default=0.0), 2),
        "loads_records": len(got["loads"]),
        "left_out": _left_out(got["loads"]),
        "ticks": run.get("ticks"),
        "late_ticks": run.get("late_ticks"),
        "late_fraction": round((run.get("late_ticks") or 0) / max(run.get("ticks") or 0, 1), 3),
        "exit": run.get("exit"),
    }


def _left_out(loads: list[dict]) -> int:
    """Estimates left out of the judgment for late ticks in their window (``LoadsRecord.left_out``, the last record's)."""
    return int(loads[-1].get("left_out", 0)) if loads else 0


def _thrust_steps(seconds: float) -> str:
    """The demo's thrust steps (0 → 100 → 200 → 150 N, 5 s each) as a ``--thrust`` profile."""
    return ",".join(f"{5 * k}:{(0.0, 100.0, 200.0, 150.0)[k % 4]:.0f}" for k in range(int(seconds // 5) + 1))


def clean(sign: float, seconds: float, seed: int = 0) -> dict:
    """Clean flight: the trials' trajectories (a new one every 10 s, from the autopilot's start) and thrust steps."""
    segments = [draw(seed * 1000 + n) for n in range(int(seconds // 10) + 2)]
    paths = [path(t, t.trajectory, random.Random(t.seed)) for t in segments]

    def motion(s: float) -> tuple[float, float]:
        return paths[int(s // 10)](s % 10)

    got = _fly(sign, seconds + START_S, motion, ["--thrust", _thrust_steps(seconds + START_S + 5)])
    loads = got["loads"]
    level = loads[0]["threshold"] if loads else math.nan
    largest = max((max(r["duct_score"], *r["leg_scores"]) for r in loads), default=0.0)
    run = got["run"]
    t0 = _sim_start_s(got["events"]) or 0.0
    details = [e for e in got["events"] if e.get("event") == "fault" and e.get("kind") in LOAD_KINDS]
    return {
        "mismatch": f"{sign:+.0f}",
        "seconds": seconds,
        "false_findings": sorted({(k, leg) for _, k, leg in _findings(got["events"])}, key=str),
        # the first few: seconds from the simulator's start, kind, detail
        "false_first": [(round(e["t_mono_s"] - t0, 2), e["kind"], e.get("detail")) for e in details[:5]],
        "estimates": len(loads),
        "estimates_hz": round(len(loads) / (seconds + START_S), 1),
        "left_out": _left_out(loads),
        "largest_statistic": round(largest, 2),
        "alarm_level": round(level, 2),
        "largest_over_level": round(largest / level, 3) if loads else None,
        "ticks": run.get("ticks"),
        "late_ticks": run.get("late_ticks"),
        "late_fraction": round((run.get("late_ticks") or 0) / max(run.get("ticks") or 0, 1), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 trials, 60 s of clean flight at each corner")
    ap.add_argument("--trials", type=int, default=None, help="default 24 (--quick: 6)")
    ap.add_argument("--first-seed", type=int, default=FIRST_SEED)
    ap.add_argument("--clean-s", type=float, default=None, help="clean flight at each corner (default 180; --quick: 60)")
    ap.add_argument("--full", action="store_true", help="every trial's result too")
    ap.add_argument("--progress", action="store_true", help="each trial's result on stderr as it is done")
    args = ap.parse_args()
    if not in_project_venv():
        reexec_in_project_venv("tests.bench.loads_service")
    n = args.trials if args.trials is not None else (6 if args.quick else 24)
    clean_s = args.clean_s if args.clean_s is not None else (60.0 if args.quick else 180.0)
    start = time.time()
    results = []
    for seed in range(args.first_seed, args.first_seed + n):
        results.append(trial(seed))
        if args.progress:
            print(json.dumps(results[-1]), file=sys.stderr, flush=True)
    cleans = [clean(s, clean_s) for s in (1.0, -1.0)] if clean_s > 0 else []
    if args.progress:
        for c in cleans:
            print(json.dumps(c), file=sys.stderr, flush=True)
    ticks = sum(r["ticks"] or 0 for r in results) + sum(c["ticks"] or 0 for c in cleans)
    late = sum(r["late_ticks"] or 0 for r in results) + sum(c["late_ticks"] or 0 for c in cleans)
    out = {
        "summary": summary(results),
        "goal_s": GOAL_S,
        "onsets_applied": sum(r["onset_applied"] for r in results),
        "clean": cleans,
        "late_ticks": {"ticks": ticks, "late": late, "fraction": round(late / max(ticks, 1), 4)},
        "left_out": sum(r["left_out"] for r in results) + sum(c["left_out"] for c in cleans),
        "wall_s": round(time.time() - start, 1),
        "load_average": [round(x, 2) for x in os.getloadavg()],  # at the end: how busy the host was
    }
    if args.full:
        out["results"] = results
    print(json.dumps(out, indent=1))
    ok = meets_goals(out["summary"], cleans)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
