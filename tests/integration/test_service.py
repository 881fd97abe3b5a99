"""The service as a process: systemd notify over a real AF_UNIX socket, SIGTERM, CAN send failures, the unit file."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from firmware_sim.runner import SimRunner
from firmware_sim.sim import Simulator
from tests.support import ROOT
from tests.support.loop_health import HELD_S, assert_never_held, longest_gap_s
from tvc.config import load_config
from tvc.control.setpoint import ScriptedSource, ScriptStep, SetpointMailbox
from tvc.io.can_adapter import ActuatorBus
from tvc.io.log import EventLog
from tvc.io.notify import Notifier
from tvc.io.script_player import ScriptPlayer
from tvc.service.loop import RequestBox, Service


def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.2)
    return sock, path


def drain(sock):
    sock.setblocking(False)
    try:
        while True:
            sock.recv(4096)
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(0.2)


def read_datagrams(sock, seconds, until=None):
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            msg = sock.recv(4096).decode()
        except TimeoutError:
            continue
        out.append((time.monotonic(), msg))
        if until and until(msg):
            break
    return out


def test_run_with_sim_speaks_the_notify_protocol_and_stops_cleanly_on_sigterm(tmp_path):
    sock, path = notify_socket(tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"}
    p = subprocess.Popen(
        [sys.executable, "-m", "tvc", "run", "--with-sim", "--script", "circle"], env=env, stderr=subprocess.PIPE, text=True
    )
    try:
        got = read_datagrams(sock, 8.0, until=lambda m: "READY=1" in m)
        assert any("READY=1" in m for _, m in got), got
        got = read_datagrams(sock, 2.0)
        watchdogs = [t for t, m in got if "WATCHDOG=1" in m]
        assert len(watchdogs) >= 7  # every 0.2 s (half of WATCHDOG_USEC)
        p.send_signal(signal.SIGUSR1)  # e-stop, latched
        t0 = time.monotonic()
        got = read_datagrams(sock, 2.0, until=lambda m: "STATUS=estop" in m)
        assert got and "STATUS=estop" in got[-1][1] and got[-1][0] - t0 < 0.5
        assert not any("STATUS=" in m for _, m in read_datagrams(sock, 1.0))  # latched: it stays
        p.send_signal(signal.SIGUSR2)  # clear: the service re-enables and tracks again
        got = read_datagrams(sock, 5.0, until=lambda m: "STATUS=active" in m)
        assert [m for _, m in got if "STATUS=" in m] == ["STATUS=enabling", "STATUS=active"]
        sigterm_at = time.monotonic()
        p.send_signal(signal.SIGTERM)
        got = read_datagrams(sock, 4.0, until=lambda m: "STOPPING=1" in m)
        assert any("STOPPING=1" in m for _, m in got)
        assert p.wait(10) == 0
        assert time.monotonic() - sigterm_at < load_config().control.stop_timeout_s + 1.0
    finally:
        if p.poll() is None:
            p.kill()
        err = p.stderr.read()  # to its end: the process has exited
        p.wait()
        p.stderr.close()
        sock.close()
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    names = [(e["component"], e["event"], e.get("state")) for e in events]
    assert ("tvc", "state", "active") in names and ("tvc", "state", "stopped") in names
    idle_after_stop = [
        e
        for e in events
        if e["component"] == "firmware_sim"
        and e["event"] == "actuator_state"
        and e["state"] == "IDLE"
        and e["previous"] == "ENABLED"
    ]
    assert {e["node"] for e in idle_after_stop} == {1, 2, 3}  # the actuators were disabled
    estopped = [
        e for e in events if e["component"] == "firmware_sim" and e["event"] == "actuator_state" and e["state"] == "ESTOP"
    ]
    assert {e["node"] for e in estopped} == {1, 2, 3}  # SIGUSR1 reached every actuator
    assert all(len(line) < 2000 for line in err.splitlines())  # one line per event, none per tick
    assert len(events) < 60


def test_notifier_abstract_namespace_and_absent_socket():
    name = f"tvc-test-{uuid.uuid4().hex}"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind("\0" + name)
    rx.settimeout(1.0)
    n = Notifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "2000000"})
    assert n.watchdog_interval_s == 2.0
    assert n.notify(READY="1", STATUS="active")
    assert rx.recv(100) == b"READY=1\nSTATUS=active"
    rx.close()
    n.close()
    assert not Notifier({}).notify(READY="1")
    other = Notifier({"NOTIFY_SOCKET": "/nonexistent/x", "WATCHDOG_USEC": "1", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None  # the watchdog is another process's
    assert not other.notify(READY="1") and other.errors == 1
    other.close()


class FlakyBus(can.BusABC):
    """A real virtual bus whose send raises CanOperationError (as SocketCAN does on ENOBUFS) while ``failing``."""

    def __init__(self, channel):
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.failing = False
        self.recv_failing = False
        self.stall_s = 0.0  # the next receive blocks this long
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        if self.failing:
            raise can.CanOperationError("Failed to transmit: No buffer space available", error_code=105)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        if self.stall_s:
            stall_s, self.stall_s = self.stall_s, 0.0
            time.sleep(stall_s)
        if self.recv_failing:
            self.recv_failing = False
            raise can.CanOperationError("Network is down", error_code=100)
        return self.inner._recv_internal(timeout)

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


def test_send_failures_and_a_failing_bus_never_stop_the_loop(tmp_path):
    cfg = load_config()
    channel = f"tvc-flaky-{uuid.uuid4().hex}"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    runner = SimRunner(Simulator(cfg, start_ns=time.monotonic_ns()), sim_bus).start()
    buses = []

    def open_bus():
        b = FlakyBus(channel)
        buses.append(b)
        return b

    log = EventLog("tvc", stream=open(os.devnull, "w"))
    actuators = ActuatorBus(open_bus, log)
    mailbox = SetpointMailbox()
    # a tilt well inside the stroke: near a stroke end, the firmware's watchdog hold sags under the load by
    # 1-2 mm while the sends fail, and out_of_stroke (disable) would rightly win over bus_error (hold)
    player = ScriptPlayer(ScriptedSource([ScriptStep(1e9, "hold", 8.0, 4.0)]), mailbox, 50.0).start()
    sock, path = notify_socket(tmp_path)
    notifier = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "200000"})
    service = Service(cfg, actuators, mailbox, log, notifier)
    states = []
    service.add_sink(lambda now, status, events: states.append(status.state.value))
    duration_s = 8.0
    t = threading.Thread(target=service.run, kwargs={"duration_s": duration_s})
    start_ns = time.monotonic_ns()
    t.start()
    try:
        time.sleep(1.5)
        assert states[-1] == "active"
        buses[-1].failing = True  # a short burst of ENOBUFS: counted, not a fault
        time.sleep(0.05)
        buses[-1].failing = False
        time.sleep(0.3)
        assert states[-1] == "active" and actuators.send_errors > 0
        buses[-1].failing = True  # sends fail for long: bus_error → hold
        time.sleep(0.3)
        drain(sock)
        beats_failing = [m for _, m in read_datagrams(sock, 0.5) if "WATCHDOG=1" in m]
        assert states[-1] == "hold", service.status().faults
        buses[-1].failing = False
        beats_healthy = [m for _, m in read_datagrams(sock, 0.5) if "WATCHDOG=1" in m]
        assert beats_failing == [] and len(beats_healthy) >= 3  # systemd would restart a service whose bus is gone
        time.sleep(1.0)
        assert states[-1] == "active"
        buses[-1].recv_failing = True  # the interface goes away: reopened
        time.sleep(1.5)
        assert len(buses) == 2 and states[-1] == "active"
        sim_bus.send(can.Message(arbitration_id=0x4, is_error_frame=True, is_extended_id=False, dlc=8))  # CAN_ERR_CRTL
        time.sleep(0.3)
        assert states[-1] == "active"
        bus_counters = service.status().rejected.can_bus
        assert bus_counters.error_frames == 1 and bus_counters.reopens == 1 and bus_counters.receive_errors == 1
        assert service.status().rejected.can_send_errors == actuators.send_errors > 0
        stall_ns = time.monotonic_ns()
        buses[-1].stall_s = 0.3  # a receive that blocks the loop: its own record of its gaps has it
        time.sleep(0.8)
        assert 0.3 <= longest_gap_s(service.stats, stall_ns) < HELD_S, list(service.stats.stalls)[-3:]
    finally:
        t.join(10)
        player.stop()
        runner.stop()
        sim_bus.shutdown()
        log.stream.close()
        notifier.close()
        sock.close()
    assert not t.is_alive()
    assert_never_held(service.stats, start_ns, service.stats.last_tick_ns)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (Debian package systemd)")
def test_systemd_unit_verifies_clean_and_scores(tmp_path, capsys):
    unit = (ROOT / "config" / "systemd" / "tvc.service").read_text()
    tvc_bin = Path(sys.executable).parent / "tvc"
    local = tmp_path / "tvc.service"
    local.write_text(unit.replace("/usr/bin/tvc", str(tvc_bin)))  # where the package puts it on a vehicle
    r = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r.stdout + r.stderr
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(ROOT / "config" / "systemd" / "tvc.service")],
        capture_output=True,
        text=True,
    )
    score = float(r.stdout.split("Overall exposure level for tvc.service:")[1].split()[0])
    with capsys.disabled():
        print(f"\n[report] systemd-analyze security --offline=yes: {score}")
    assert score <= 2.0
    for key in (
        "Type=notify",
        "WatchdogSec=",
        "DynamicUser=yes",
        "StateDirectory=tvc",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_CAN",
        "CapabilityBoundingSet=\n",
    ):
        assert key in unit
    # the vehicle drop-in (a serial MAVLink line, the vehicle's network) verifies too, and costs little
    dropin = (ROOT / "config" / "systemd" / "tvc.service.d" / "vehicle.conf.example").read_text()
    local.write_text(local.read_text() + "\n" + dropin)
    r = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r.stdout + r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(local)], capture_output=True, text=True)
    with_dropin = float(r.stdout.split("Overall exposure level for tvc.service:")[1].split()[0])
    with capsys.disabled():
        print(f"[report] with the vehicle drop-in: {with_dropin}")
    assert score < with_dropin <= 2.5


def test_a_receiver_that_does_not_read_never_blocks_the_notifier(tmp_path):
    sock, path = notify_socket(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": str(path)})
    t0 = time.monotonic()
    sent = sum(n.notify(WATCHDOG="1") for _ in range(2000))  # nobody reads: the queue fills after a few hundred
    assert time.monotonic() - t0 < 1.0
    assert sent < 2000 and n.errors == 2000 - sent
    n.close()
    sock.close()


def test_a_signal_handler_that_interrupts_take_neither_deadlocks_nor_loses_its_request():
    """SIGTERM/SIGUSR1 run their handlers in the loop's thread, possibly in the middle of ``take``: the
    handler's request must neither block (a lock held by ``take`` deadlocked the service) nor be lost."""
    box = RequestBox()
    real = box._q

    class SignalInsideTake:
        """The queue as take() sees it, with a signal landing in its first call (``empty``, then ``get_nowait``)."""

        interrupted = False

        def put(self, item):
            real.put(item)

        def _signal(self):
            if not self.interrupted:
                self.interrupted = True
                box.estop()
                box.stop()

        def empty(self):
            self._signal()
            return real.empty()

        def get_nowait(self):
            self._signal()
            return real.get_nowait()

    box._q = SignalInsideTake()  # type: ignore[assignment]
    done = threading.Event()
    taken = []
    worker = threading.Thread(target=lambda: (taken.append(box.take()), done.set()), daemon=True)
    worker.start()
    assert done.wait(2.0), "take() deadlocked on a request made while it ran"
    box._q = real
    first, second = taken[0], box.take()
    assert first.stop and second.stop  # stop persists
    assert first.estop or second.estop  # the e-stop is taken by this tick or the next, never lost
    assert not box.take().estop  # and only once


def test_tvc_run_with_json_prints_a_final_summary():
    """The CLI's `tvc run --json` in real time (a serial test: tests/integration/test_cli.py runs beside others)."""
    cmd = [
        sys.executable,
        "-m",
        "tvc",
        "run",
        "--with-sim",
        "--no-mavlink",
        "--script",
        "circle",
        "--duration-s",
        "1.5",
        "--json",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["exit"] == 0 and out["state"] == "stopped" and out["faults"] == []
    assert 300 <= out["ticks"] <= 600  # 1.5 s at 200 Hz, then the stop (neutral, disable)
    # the service's own CPU at the end: the loop's per tick over its ring, the simulator's thread apart
    cpu = out["cpu"]
    assert 0 < cpu["tick_us"]["median_us"] <= cpu["tick_us"]["p99_us"] <= cpu["tick_us"]["max_us"]
    assert cpu["tick_us"]["median_us"] < 5000.0 and 100 <= cpu["tick_us"]["n"] <= 1000
    names = {t["name"] for t in cpu["threads"]}
    assert {"loop", "firmware_sim", "script"} <= names and 0.0 < cpu["simulator_share"] < 1.1
