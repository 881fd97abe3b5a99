"""Issue 16.4's no-false-alarm soak: `python3 -m tests.bench.soak [--minutes 10]` prints one JSON object.

The demo script over and over for ``--minutes`` of virtual time, in the test of
tests/unit/control/test_fouling.py's conditions: the load monitor in the loop, duct loads at 2.5 m/s, thrust
steps 0/100/200/150 N every 5 s, issue 16.2's wrong model at both corners (+ and −) with 2 N RMS force noise.
The two corners run in two processes. The default test run flies 130 s of it (10 minutes take about 3 minutes
of CPU a corner): this is the long form, not part of the default run.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

from tests.bench.run import in_project_venv, reexec_in_project_venv

CHUNK_S = 10.0  # the outputs of this much flight are checked, then dropped (10 minutes of them would not fit)


def soak(sign: float, minutes: float) -> dict:
    import numpy as np  # the project's environment: main re-runs this module there first

    from tests.support.loads import demo, demo_thrust, fly, load_kinds
    from tests.support.response import duct_rig, mismatch

    start = time.process_time()
    rig = duct_rig(monitor=True, sim=mismatch(sign)).active()
    t0 = rig.now_ns
    setpoint = demo(rig, t0)
    findings: set[tuple[str, int | None]] = set()
    flown_s = 0.0
    while flown_s < minutes * 60.0:
        outs = fly(rig, CHUNK_S, setpoint, demo_thrust, t0_ns=t0)
        findings |= {(str(kind.value), leg) for kind, leg in load_kinds(outs)}
        flown_s += CHUNK_S
    scores = np.array([(*r.leg_scores, r.duct_score) for r in rig.loads])
    thrust = np.array([r.thrust_n for r in rig.loads])
    return {
        "mismatch": f"{sign:+.0f}",
        "virtual_s": flown_s,
        "findings": sorted(findings, key=str),
        "estimates": len(rig.loads),
        "largest_statistic_legs": scores[:, :3].max(axis=0).round(2).tolist(),
        "largest_statistic_duct": round(float(scores[:, 3].max()), 2),
        "alarm_level": round(float(rig.loads[-1].threshold), 2),
        "thrust_n_min_max": [round(float(thrust.min()), 1), round(float(thrust.max()), 1)],
        "cpu_s": round(time.process_time() - start, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    if not in_project_venv():
        reexec_in_project_venv("tests.bench.soak")
    with ProcessPoolExecutor(2) as pool:
        runs = list(pool.map(soak, (1.0, -1.0), (args.minutes, args.minutes)))
    print(json.dumps({"soak": runs, "false_alarms": sum(len(r["findings"]) for r in runs)}, indent=1))
    return 0 if all(not r["findings"] for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
