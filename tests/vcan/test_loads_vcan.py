"""The load monitor over vcan: `tvc run` (the monitor on) against `tvc sim`, separate processes, the simulator's
loads changed by SimLoad frames on the bus as the demo changes them (issue 16.3-16.5 shown over a real CAN stack).

Its estimates are read as they come (a Zenoh subscriber to the loads alone, connected to the driver's peer), so
each step waits for what it needs: enough estimates at neutral, the thrust at its new level, the rope found. How
fast and how precisely the monitor finds them is virtual time's (tests/unit/control/test_fouling.py,
test_load_estimator.py): where the guest leaves the monitor little slack it runs less often (it yields to the loop).
"""

import json
import signal
import socket
import statistics
import threading
import time

import pytest
import zenoh

from tests.support.processes import start_tvc as start
from tests.support.processes import wait_for_line
from tvc.io.can_adapter import send_once
from tvc.protocol.codec import Codec, SimLoad, SimLoadQuantity

pytestmark = pytest.mark.vcan
ROPE_N = 30.0  # the demo's rope
WAIT_S = 90.0  # for each step: generous, the monitor's rate is what the guest's slack leaves it (39 s seen)


def events(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.startswith("{")]


def free_tcp_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait_until(pred, timeout_s):
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() >= end:
            return False
        time.sleep(0.05)
    return True


class Loads:
    """The driver's load estimates off Zenoh, as they come."""

    def __init__(self, port):
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        c.insert_json5("connect/timeout_ms", "-1")
        self.session = zenoh.open(c)
        self.lock = threading.Lock()
        self.items = []  # (monotonic s, estimate)
        self.sub = self.session.declare_subscriber("auv/tvc/loads", self._on)

    def _on(self, sample):
        item = (time.monotonic(), json.loads(sample.payload.to_bytes()))
        with self.lock:
            self.items.append(item)

    def since(self, t0):
        with self.lock:
            return [m for t, m in self.items if t >= t0]

    def close(self):
        self.sub.undeclare()
        self.session.close()


def test_the_monitor_follows_the_thrust_and_finds_a_rope_over_vcan(vcan, tmp_path, capsys):
    codec = Codec.from_file()
    port = free_tcp_port()
    config = tmp_path / "tvc.toml"
    config.write_text(
        f'[control]\nload_monitor = true\n[telemetry]\nzenoh_mode = "peer"\nzenoh_listen = ["tcp/127.0.0.1:{port}"]\n'
        "record = false\n"
    )
    sim = start(["sim", "--interface", "socketcan", "--channel", vcan], tmp_path / "sim.log")
    run = loads = None
    run_log = tmp_path / "run.log"
    report = {}
    try:
        wait_for_line(tmp_path / "sim.log", '"started"')
        cmd = ["run", "--config", str(config), "--interface", "socketcan", "--channel", vcan, "--no-mavlink"]
        run = start(cmd, run_log)
        wait_for_line(run_log, '"active"')
        loads = Loads(port)
        t0 = time.monotonic()
        # at neutral (no setpoint): the detector learns what the model gets wrong there
        assert wait_until(lambda: len(loads.since(t0)) >= 20 and time.monotonic() - t0 >= 2.0, WAIT_S), report
        before = [m["thrust_n"] for m in loads.since(t0)]
        report["thrust_before_n"] = round(statistics.median(before), 1)
        send_once("socketcan", vcan, [codec.encode(SimLoad(SimLoadQuantity.THRUST, 120.0))])  # the propeller slows
        t1 = time.monotonic()

        def slowed():
            new = [m["thrust_n"] for m in loads.since(t1)][5:]  # past the estimates of windows that began before
            return len(new) >= 10 and abs(statistics.median(new[-10:]) - 120.0) <= 10.0

        followed = wait_until(slowed, WAIT_S)
        after = [m["thrust_n"] for m in loads.since(t1)][5:]
        report["thrust_after_n"] = round(statistics.median(after[-10:]), 1) if after else None
        report["thrust_after_s"] = round(time.monotonic() - t1, 2)
        assert followed, report
        caught = time.monotonic()
        send_once("socketcan", vcan, [codec.encode(SimLoad(SimLoadQuantity.LATERAL_I, ROPE_N))])  # a rope catches

        def rope():
            return [e for e in events(run_log) if e["event"] == "fault" and e["kind"] == "duct_fouling"]

        found = wait_until(lambda: bool(rope()), WAIT_S)
        report["rope_found_s"] = round(rope()[0]["t_mono_s"] - caught, 2) if found else None
        report["estimates"] = len(loads.since(t0))
        run.send_signal(signal.SIGTERM)
        assert run.wait(30) == 0, run_log.read_text()[-3000:]
    finally:
        if loads is not None:
            loads.close()
        for p in (run, sim):
            if p is not None and p.poll() is None:
                p.terminate()
            if p is not None:
                p.wait(10)
    log = events(run_log)
    others = [(e["kind"], e.get("leg")) for e in log if e["event"] == "fault" and e["kind"] != "duct_fouling"]
    report["other_faults"] = others
    with capsys.disabled():
        print(f"\n[report] load monitor over vcan: {report}")
    assert report["thrust_before_n"] == pytest.approx(200.0, abs=10.0), report
    f = rope()[0] if found else None
    assert f is not None and f["action"] == "report" and f.get("leg") is None, report  # found, attributed, reported
    # a starved guest may starve the simulator past the feedback timeout (silent, then heard again); nothing else
    assert all(kind == "silent" for kind, _ in others), report
