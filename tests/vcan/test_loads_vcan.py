"""The load monitor over vcan: `tvc run` (the monitor on) against `tvc sim`, separate processes, the simulator's
loads changed by SimLoad frames on the bus as the demo changes them (issue 16.3-16.5 shown over a real CAN stack)."""

import json
import signal
import time

import numpy as np
import pytest

from tests.support.processes import start_tvc as start
from tests.support.processes import wait_for_line
from tvc.io.can_adapter import send_once
from tvc.io.recorder import read
from tvc.protocol.codec import Codec, SimLoad, SimLoadQuantity

pytestmark = pytest.mark.vcan
ROPE_N = 30.0  # the demo's rope
FOUND_GOAL_S = 1.0  # issue 16.4: found within 1 s
FOUND_ANY_S = 3.0  # in a guest whose one CPU starves the loop, and the monitor's work waits for slack (counted)
# long enough for five estimates on each side where the guest leaves the monitor 4 Hz of slack (a CI run: 41
# estimates in all, 12 before the slow-down and 4 in the 1.7 s after it, with 42 % of the ticks late)
NEUTRAL_S, SLOWED_S = 4.0, 4.0


def events(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def test_the_monitor_follows_the_thrust_and_finds_a_rope_over_vcan(vcan, tmp_path, capsys):
    codec = Codec.from_file()
    config = tmp_path / "tvc.toml"
    config.write_text("[control]\nload_monitor = true\n[telemetry]\nzenoh_enabled = false\n")
    sim = start(["sim", "--interface", "socketcan", "--channel", vcan], tmp_path / "sim.log")
    run = None
    try:
        wait_for_line(tmp_path / "sim.log", '"started"')
        run = start(
            [
                "run",
                "--config",
                str(config),
                "--interface",
                "socketcan",
                "--channel",
                vcan,
                "--no-mavlink",
                "--record-dir",
                str(tmp_path / "rec"),
            ],
            tmp_path / "run.log",
        )
        wait_for_line(tmp_path / "run.log", '"active"')
        time.sleep(NEUTRAL_S)  # at neutral (no setpoint): the detector learns what the model gets wrong there
        slowed_ns = time.monotonic_ns()
        send_once("socketcan", vcan, [codec.encode(SimLoad(SimLoadQuantity.THRUST, 120.0))])  # the propeller slows
        time.sleep(SLOWED_S)
        caught = time.monotonic()
        send_once("socketcan", vcan, [codec.encode(SimLoad(SimLoadQuantity.LATERAL_I, ROPE_N))])  # a rope catches
        time.sleep(FOUND_ANY_S + 1.0)
        run.send_signal(signal.SIGTERM)
        assert run.wait(20) == 0, (tmp_path / "run.log").read_text()[-3000:]
    finally:
        for p in (run, sim):
            if p is not None and p.poll() is None:
                p.terminate()
            if p is not None:
                p.wait(10)
    log = events(tmp_path / "run.log")
    found = [e for e in log if e["event"] == "fault" and e["kind"] == "duct_fouling"]
    others = [(e["kind"], e.get("leg")) for e in log if e["event"] == "fault" and e["kind"] != "duct_fouling"]
    rec = read(sorted((tmp_path / "rec").glob("*.mcap")))
    loads = [m for _, m in rec.messages["/tvc/loads"]]
    states = [m for _, m in rec.messages["/tvc/state"]]
    late, ticks = (states[-1]["loop"]["late_ticks"], states[-1]["loop"]["ticks"]) if states else (0, 0)
    thrust_before = [m["thrust_n"] for m in loads if m["estimate_ns"] < slowed_ns]
    thrust_after = [m["thrust_n"] for m in loads if slowed_ns + 0.3e9 < m["estimate_ns"] < slowed_ns + SLOWED_S * 1e9]
    delay_s = found[0]["t_mono_s"] - caught if found else None
    report = (
        f"[report] load monitor over vcan: {len(loads)} estimates, thrust {np.median(thrust_before):.1f} N, then "
        f"{np.median(thrust_after):.1f} N after the slow-down to 120 N; rope {ROPE_N:g} N found after "
        f"{'never' if delay_s is None else f'{delay_s:.2f} s'} ({found[0]['detail'] if found else '-'}); "
        f"other faults {others}; late ticks {late} of {ticks}"
    )
    with capsys.disabled():
        print("\n" + report)
    # enough estimates for the medians. The monitor yields to the loop: where the guest leaves the loop no 2 ms of
    # slack it puts its halves off (a contended host gave 8 before the slow-down); its rate is the benchmark's
    assert len(thrust_before) >= 5 and len(thrust_after) >= 5, report
    assert np.median(thrust_before) == pytest.approx(200.0, abs=10.0), report
    assert np.median(thrust_after) == pytest.approx(120.0, abs=10.0), report
    assert found and found[0]["action"] == "report" and found[0].get("leg") is None, report
    # the goal where the loop kept time (≤ 2 % of its ticks late); a looser bound where the guest starved it
    assert 0.0 < delay_s <= (FOUND_GOAL_S if late <= 0.02 * ticks else FOUND_ANY_S), report
    assert all(kind == "silent" for kind, _ in others), report  # a starved guest may miss feedback; nothing else
