"""The kernels of this tree against another commit's, in one run: `python3 -m tests.bench.against [REF]`.

REF (default 02a2903, the last commit of the flat layout before issue 12) is checked out in a temporary
git worktree. Each measurement runs in its own process with one tree first on ``sys.path``, the trees
alternating for ``--rounds`` rounds; a figure is the median over the rounds. Time is the thread's CPU
time (``time.thread_time_ns``) of the fastest batch of 50 calls, so another process's load on the shared
cores moves it little. The scenario is the same for both trees: IK, FK warm and cold, the active tick with
a setpoint inside the reach (8°, 4°) and one clamped to its boundary (20° at φ = 1 rad), each fed live
(flickering) sensor readings, and the simulator's real-time factor over 10 s of the paper's circle.
Then the running service of each tree (``--service-rounds`` rounds, alternating): `tvc run --with-sim --script
circle` with the tree's packaged configuration, its loop thread's CPU per tick and the driver's threads' share of a
core read from /proc from outside (tests/bench/service_cpu.py; the old tree does not report itself), the simulator's
thread left out. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.bench.run import in_project_venv, reexec_in_project_venv
from tests.bench.service_cpu import run_service
from tests.support import ROOT

MEASURE = r"""
import json, math, sys, time
from dataclasses import replace
root = sys.argv[1]
flat = not (__import__("pathlib").Path(root) / "src/tvc/control").is_dir()  # before issue 12's packages
sys.path[:0] = [f"{root}/src", f"{root}/tests", root] if flat else [f"{root}/src", root]
if flat:
    from rig import Rig
    from tvc.core import TickInput
    from tvc.kinematics import Kinematics
else:
    from tests.support.rig import Rig
    from tvc.control.tick import TickInput
    from tvc.mechanism.kinematics import Kinematics
from firmware_sim.offline import run_offline
from tvc.config import load_config
import tvc
assert tvc.__file__.startswith(root), tvc.__file__

def timed_us(fn, n, batch=50):
    best = math.inf
    for _ in range(max(1, n // batch)):
        t = time.thread_time_ns()
        for _ in range(batch):
            fn()
        best = min(best, (time.thread_time_ns() - t) / batch)
    return best / 1e3

def make_tick(alpha_deg, beta_deg):
    rig = Rig(**({} if flat else {"control": {"load_feedforward": False}})).active()  # like for like: no feedforward
    rig.run(1.0, rig.angle(alpha_deg, beta_deg))  # at rest where the tick is asked to hold: the legs follow
    fb, hb = rig.bus.snapshot()
    t = [rig.now_ns]
    last = rig.mailbox.latest()
    extra = {} if flat else {"gains": rig.bus.gains()}
    def tick():
        t[0] += rig.period_ns
        flicker = 0.001 * ((t[0] // rig.period_ns) % 2)  # a live sensor: frozen readings are a stuck-sensor fault
        fresh = tuple(replace(f, stamp_ns=t[0], frame_ns=t[0], length_mm=f.length_mm + flicker) for f in fb)
        beat = tuple(replace(h, stamp_ns=t[0]) for h in hb)
        sp = type(last)(last.mode, t[0], "bench", math.radians(alpha_deg), math.radians(beta_deg))
        rig.bus.frames_for(rig.core.tick(TickInput(t[0], rig.period_ns, fresh, beat, sp, **extra)))
    tick.core = rig.core
    return tick

cfg = load_config()
kin = Kinematics(cfg.geometry)
legs = kin.legs(0.1, 0.2)
guess = kin.forward(kin.legs(0.099, 0.2)).leg_angles_rad
inside, clamped = make_tick(8.0, 4.0), make_tick(20.0 * math.cos(1.0), 20.0 * math.sin(1.0))
for fn in (lambda: kin.inverse(0.1, 0.2), inside, clamped):
    timed_us(fn, 300)
n = 10000
out = {
    "ik_us": timed_us(lambda: kin.inverse(0.1, 0.2), n),
    "fk_warm_us": timed_us(lambda: kin.forward(legs, guess), n),
    "fk_cold_us": timed_us(lambda: kin.forward(legs), n // 4),
    "tick_inside_us": timed_us(inside, n // 4),
    "tick_clamped_us": timed_us(clamped, n // 4),
}
states = {inside.core.state.value, clamped.core.state.value}
assert states == {"active"}, states  # the tick measured is the tracking one
out["sim_real_time_factor"] = run_offline(cfg, 10.0).real_time_factor
print(json.dumps(out))
"""


def measure(root: Path) -> dict[str, float]:
    p = subprocess.run([sys.executable, "-c", MEASURE, str(root)], capture_output=True, text=True, cwd=tempfile.gettempdir())
    if p.returncode != 0:
        raise SystemExit(f"measuring {root} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout)


def _compared(services: dict[str, list[dict]]) -> dict:
    """The service's figures of both trees: medians over the rounds, the ratio, the ranges."""
    out: dict = {}
    if not services["old"]:
        return out
    for key in ("loop_cpu_per_tick_us", "loop_share", "driver_share", "simulator_share"):
        old = [x[key] for x in services["old"]]
        new = [x[key] for x in services["new"]]
        out[key] = {
            "old": round(statistics.median(old), 4),
            "new": round(statistics.median(new), 4),
            "new_over_old": round(statistics.median(new) / max(statistics.median(old), 1e-9), 3),
            "range_old": [min(old), max(old)],
            "range_new": [min(new), max(new)],
        }
    out["late_ticks"] = {k: [x["late_ticks"] for x in v] for k, v in services.items()}
    out["threads_share"] = {k: [x["threads_share"] for x in v] for k, v in services.items()}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ref", nargs="?", default="02a2903", help="the commit to compare with (default: %(default)s)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--service-rounds", type=int, default=2, help="rounds of the running service (0: none)")
    ap.add_argument("--service-s", type=float, default=12.0, help="each service run's window")
    ap.add_argument("--service-monitor", action="store_true", help="each service round also with the load monitor on")
    args = ap.parse_args()
    if not in_project_venv():
        reexec_in_project_venv("tests.bench.against")
    with tempfile.TemporaryDirectory(prefix="tvc-against-") as tmp:
        other = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(other), args.ref], check=True)
        try:
            trees = {"old": other, "new": ROOT}
            runs: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
            for r in range(args.rounds):
                for name in ("old", "new") if r % 2 == 0 else ("new", "old"):
                    runs[name].append(measure(trees[name]))
            services: dict[str, list[dict]] = {"old": [], "new": []}
            monitored: dict[str, list[dict]] = {"old": [], "new": []}
            for r in range(args.service_rounds):
                for name in ("old", "new") if r % 2 == 0 else ("new", "old"):
                    services[name].append(run_service(trees[name], args.service_s, None))
                    if args.service_monitor:
                        monitored[name].append(run_service(trees[name], args.service_s, True))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)], check=False)
    figures = {}
    for key in runs["old"][0]:
        old = [x[key] for x in runs["old"]]
        new = [x[key] for x in runs["new"]]
        figures[key] = {
            "old": round(statistics.median(old), 2),
            "new": round(statistics.median(new), 2),
            "new_over_old": round(statistics.median(new) / statistics.median(old), 3),
            "range_old": [round(min(old), 2), round(max(old), 2)],
            "range_new": [round(min(new), 2), round(max(new), 2)],
        }
    service = _compared(services)
    if services["old"]:
        service["kernel_tick_over_service_tick"] = {
            "new": round(figures["tick_clamped_us"]["new"] / service["loop_cpu_per_tick_us"]["new"], 3),
            "old": round(figures["tick_clamped_us"]["old"] / service["loop_cpu_per_tick_us"]["old"], 3),
        }
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout
    out = {"old": args.ref, "new": head.strip(), "rounds": args.rounds, "kernels": figures}
    if service:
        out["service"] = {"rounds": args.service_rounds, "window_s": args.service_s, **service}
    if monitored["old"]:
        out["service_load_monitor_on"] = _compared(monitored)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
