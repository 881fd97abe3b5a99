"""The service in one process, as the serial tests run it: the loop's late ticks and the topics' rates in wall time.

`python3 -m tests.bench.run --service` (also part of the whole run). `tvc run --with-sim --script circle` built in
this process (the simulator shares the interpreter), the load monitor on, telemetry to a Zenoh router process on
loopback and an MCAP recording; a subscriber counts the topics. Two windows: the router up, then killed. The goals
(which the integration tests asserted in wall time until a slower CI host made them the host's figures): late ticks
at most 2 % of a window's ticks, router up or down; state 20 ± 3 Hz; setpoints and load estimates 50 ± 8 Hz.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from tests.support.rig import RunningService
from tests.support.zenoh_router import client_session, free_tcp_port, start_router

GOALS = {"late_fraction_max": 0.02, "state_hz": (17.0, 23.0), "setpoints_hz": (42.0, 58.0), "loads_hz": (42.0, 58.0)}


def service(seconds: float) -> dict:
    port = free_tcp_port()
    router = start_router(port)
    session = client_session(port)
    counts: Counter[str] = Counter()
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            counts[str(sample.key_expr).removeprefix("auv/tvc/")] += 1

    sub = session.declare_subscriber("auv/tvc/**", on_sample)
    out: dict = {"seconds": seconds, "goals": GOALS}
    with tempfile.TemporaryDirectory() as tmp:
        telemetry = {"zenoh_mode": "client", "zenoh_connect": [f"tcp/127.0.0.1:{port}"], "record_dir": tmp}
        overrides = {"telemetry": telemetry, "mavlink": {"enabled": False}, "control": {"load_monitor": True}}
        with RunningService(Path(tmp), overrides, script_name="circle") as run:
            stats = run.service.stats
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline and run.service.core.state.value != "active":
                time.sleep(0.1)
            time.sleep(1.0)

            def window() -> dict:
                with lock:
                    counts.clear()
                before = stats.ticks, stats.late_ticks, stats.loads_records, stats.loads_deferred, time.monotonic()
                time.sleep(seconds)
                with lock:
                    got = dict(counts)
                elapsed = time.monotonic() - before[4]
                ticks, late = stats.ticks - before[0], stats.late_ticks - before[1]
                return {
                    "ticks": ticks,
                    "late_ticks": late,
                    "late_fraction": round(late / max(ticks, 1), 4),
                    "loads_records_hz": round((stats.loads_records - before[2]) / elapsed, 1),
                    "loads_deferred": stats.loads_deferred - before[3],
                    "rates_hz": {k: round(n / elapsed, 1) for k, n in sorted(got.items())},
                }

            up = window()
            router.kill()
            router.wait()
            down = window()
    sub.undeclare()
    session.close()
    assert router.stdout is not None
    router.stdout.close()
    rates = up["rates_hz"]

    def within(key: str, lo_hi: tuple[float, float]) -> bool:
        return lo_hi[0] <= rates.get(key, 0.0) <= lo_hi[1]

    out["router_up"], out["router_down"] = up, down
    out["met"] = {
        "late_router_up": up["late_fraction"] <= GOALS["late_fraction_max"],
        "late_router_down": down["late_fraction"] <= GOALS["late_fraction_max"],
        "state_hz": within("state", GOALS["state_hz"]),
        "setpoints_hz": within("setpoints", GOALS["setpoints_hz"]),
        "loads_hz": within("loads", GOALS["loads_hz"]),
    }
    return out
