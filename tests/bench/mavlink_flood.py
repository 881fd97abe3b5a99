"""The gimbal status under a MAVLink flood: the project's fuzz at full speed from another process.

``python -m tests.bench.mavlink_flood [--seconds 10] [--json FILE]`` (also ``python -m tests.bench.run
--mavlink-flood``). The service runs in this process with simulated actuators; a listening autopilot (the fuzz
test's ``Watcher``, a peer of the device) records when the device's HEARTBEAT and GIMBAL_DEVICE_ATTITUDE_STATUS
arrive while ``tests.support.mavlink_flood`` sends seeded fuzz datagrams from 4 sockets without pause. Printed
as JSON: the worst gaps and the rates of both streams during the flood, the datagrams sent and handled per
second, the messages handled per second, the device's flood counters (cycles that hit the bound, datagrams the
kernel dropped), the control loop's late ticks; and the same figures for a quiet window of the same length just
before (the reference: what the host does without a flood). The goals (ArduPilot calls a mount unhealthy after 1 s without
a status): worst status gap ≤ 0.3 s, worst heartbeat gap ≤ 1.5 s.
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from pathlib import Path

from tests.integration.test_fuzz_mavlink import SEED, Watcher
from tests.integration.test_mavlink import Device, discover
from tests.support.mavlink_flood import Flood

GOALS = {"status_gap_s_max": 0.3, "heartbeat_gap_s_max": 1.5}
CLIENTS = 4
COUNTERS = ("datagrams", "messages", "flood_cycles", "kernel_dropped", "datagram_cut", "internal_errors")


def flood(seconds: float, seed: int = SEED, nice: int = 0, quiet: bool = True) -> dict:
    """One flood of ``seconds`` against a fresh service: the figures above (``quiet``: with the quiet window first;
    ``nice``: the flood process's niceness, 19 for a flood that takes only CPU the service leaves, as one from the
    network would)."""
    with tempfile.TemporaryDirectory() as tmp, Device(Path(tmp)) as d:
        dev = d.built.mavlink
        sent_at: list[float] = []  # when the device sent each status (its own side of the gap)
        send_status = dev.attitude_out.status

        def recording(status):
            sent_at.append(time.monotonic())
            send_status(status)

        dev.attitude_out.status = recording
        watcher = Watcher(d.port)
        discover(watcher.ap)
        watcher.start()
        time.sleep(1.0)  # the streams running before the flood
        q0, late_q0 = time.monotonic(), d.service.stats.late_ticks
        time.sleep(seconds if quiet else 0.0)  # a quiet window of the same length: the reference
        q1, quiet_late = time.monotonic(), d.service.stats.late_ticks - late_q0
        f = Flood(d.port, seconds, seed, CLIENTS, d.service.params.names(), nice)
        try:
            before = dev.snapshot_counters()
            late0 = d.service.stats.late_ticks
            f.start()
            sent = f.result()
            t0, t1 = f.started_s, f.started_s + sent["seconds"]
            after = dev.snapshot_counters()
            late = d.service.stats.late_ticks - late0
        finally:
            f.kill()
            watcher.stop.set()
            watcher.join(2)
            watcher.ap.close()
        window_s = t1 - t0
        hb_gap_s, status_gap_s = watcher.worst_gaps(t0, t1)
        quiet_hb_gap_s, quiet_status_gap_s = watcher.worst_gaps(q0, q1)
        in_window = [t0] + [t for t in sent_at if t0 <= t <= t1] + [t1]
        device_gap_s = max(b - a for a, b in itertools.pairwise(in_window))
        delta = {k: after.get(k, 0) - before.get(k, 0) for k in COUNTERS}
        return {
            "seconds": round(window_s, 2),
            "seed": seed,
            "flood_nice": nice,
            "goals": GOALS,
            "worst_status_gap_s": round(status_gap_s, 3),
            "worst_heartbeat_gap_s": round(hb_gap_s, 3),
            "worst_status_gap_at_the_device_s": round(device_gap_s, 3),
            "status_hz": round(sum(t0 <= t <= t1 for t in watcher.statuses) / window_s, 1),
            "heartbeat_hz": round(sum(t0 <= t <= t1 for t in watcher.heartbeats) / window_s, 2),
            "sent_per_s": round(sent["sent"] / window_s),
            "datagrams_handled_per_s": round(delta["datagrams"] / window_s),
            "messages_handled_per_s": round(delta["messages"] / window_s),
            "flood_cycles": delta["flood_cycles"],
            "kernel_dropped": delta["kernel_dropped"],
            "datagram_cut": delta["datagram_cut"],
            "internal_errors": delta["internal_errors"],
            "late_ticks": late,
            "peers": after.get("peers", 0),
            "quiet": None
            if not quiet
            else {
                "worst_status_gap_s": round(quiet_status_gap_s, 3),
                "worst_heartbeat_gap_s": round(quiet_hb_gap_s, 3),
                "status_hz": round(sum(q0 <= t <= q1 for t in watcher.statuses) / (q1 - q0), 1),
                "late_ticks": quiet_late,
            },
            "met": status_gap_s <= GOALS["status_gap_s_max"] and hb_gap_s <= GOALS["heartbeat_gap_s_max"],
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--nice", type=int, default=0, help="the flood process's niceness (19: it takes only spare CPU)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    result = {"mavlink_flood": flood(args.seconds, args.seed, args.nice)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
