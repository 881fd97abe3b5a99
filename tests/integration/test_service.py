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
from tests.support.loop_health import HELD_S, Mark, assert_never_held, assert_ticked, longest_gap_s
from tests.support.waits import until
from tvc.config import load_config
from tvc.control.setpoint import ScriptedSource, ScriptStep
from tvc.control.status import FaultRaised
from tvc.faults import FaultKind
from tvc.io.can_adapter import ActuatorBus
from tvc.io.log import EventLog
from tvc.io.mailbox import SetpointMailbox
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


def watchdogs(sock, count, timeout_s):
    """The WATCHDOG=1 datagrams until ``count`` of them came or ``timeout_s`` passed."""
    beats = []
    read_datagrams(sock, timeout_s, until=lambda m: beats.append("WATCHDOG=1" in m) or sum(beats) >= count)
    return sum(beats)


def test_run_with_sim_speaks_the_notify_protocol_and_stops_cleanly_on_sigterm(tmp_path):
    sock, path = notify_socket(tmp_path)
    env = {**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"}
    p = subprocess.Popen(
        [sys.executable, "-m", "tvc", "run", "--with-sim", "--script", "circle"],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        got = read_datagrams(sock, 30.0, until=lambda m: "READY=1" in m)
        assert any("READY=1" in m for _, m in got), got
        assert watchdogs(sock, 5, 30.0) == 5  # every 0.2 s (half of WATCHDOG_USEC) while healthy
        p.send_signal(signal.SIGUSR1)  # e-stop, latched
        got = read_datagrams(sock, 5.0, until=lambda m: "STATUS=estop" in m)
        assert got and "STATUS=estop" in got[-1][1]
        assert not any("STATUS=" in m for _, m in read_datagrams(sock, 0.5))  # latched: it stays
        p.send_signal(signal.SIGUSR2)  # clear: the service re-enables and tracks again
        got = read_datagrams(sock, 20.0, until=lambda m: "STATUS=active" in m)
        statuses = [m for _, m in got if "STATUS=" in m]
        assert statuses[0] == "STATUS=enabling" and statuses[-1] == "STATUS=active", statuses
        # between them at most a hold for silent legs: the simulator in the service's process starved by the host
        assert all(m in ("STATUS=enabling", "STATUS=active") or m.startswith("STATUS=hold (silent") for m in statuses), statuses
        p.send_signal(signal.SIGTERM)
        got = read_datagrams(sock, 10.0, until=lambda m: "STOPPING=1" in m)
        assert any("STOPPING=1" in m for _, m in got)
        # the stop takes the service's stop_timeout_s at most on its own clock; in wall time, generously more
        assert p.wait(5 * load_config().control.stop_timeout_s + 10) == 0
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
    assert len(events) < 300  # a run of thousands of ticks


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
    """A real virtual bus whose send raises CanOperationError (as SocketCAN does on ENOBUFS) while ``failing``
    or for the next ``fail_sends`` frames."""

    def __init__(self, channel):
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.failing = False
        self.fail_sends = 0
        self.recv_failing = False
        self.stall_s = 0.0  # the next receive blocks this long
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        if self.fail_sends > 0 or self.failing:
            self.fail_sends = max(0, self.fail_sends - 1)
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
    states, raised = [], []

    def sink(now, status, events):
        states.append(status.state.value)
        raised.extend(e.kind for e in events if isinstance(e, FaultRaised))

    service.add_sink(sink)
    state = lambda: states[-1] if states else None  # noqa: E731
    faults = lambda: {f.kind for f in service.status().faults}  # noqa: E731
    t = threading.Thread(target=service.run)
    start = Mark.of(service.stats)
    t.start()
    try:
        assert until(lambda: state() == "active", 20.0), state()
        buses[-1].fail_sends = 3  # a burst of ENOBUFS within a tick's frames: counted, not a fault
        assert until(lambda: buses[-1].fail_sends == 0 and actuators.send_errors == 3, 5.0), actuators.send_errors
        ticks = service.stats.ticks
        assert until(lambda: service.stats.ticks > ticks + 20, 5.0)
        assert FaultKind.BUS_ERROR not in raised, raised
        # (a host that starves the simulator in this process for 100 ms makes the legs silent meanwhile: a hold,
        # the actuators' and not the bus's, and the service comes back from it)
        assert until(lambda: state() == "active", 20.0), faults()
        buses[-1].failing = True  # sends fail for long: bus_error → hold
        assert until(lambda: state() == "hold" and FaultKind.BUS_ERROR in faults(), 5.0), faults()
        drain(sock)
        assert watchdogs(sock, 1, 0.5) == 0  # systemd would restart a service whose bus is gone
        buses[-1].failing = False
        assert watchdogs(sock, 3, 10.0) == 3
        assert until(lambda: state() == "active", 10.0), service.status().faults
        buses[-1].recv_failing = True  # the interface goes away: reopened
        assert until(lambda: len(buses) == 2 and state() == "active", 10.0), (len(buses), state())
        sim_bus.send(can.Message(arbitration_id=0x4, is_error_frame=True, is_extended_id=False, dlc=8))  # CAN_ERR_CRTL
        assert until(lambda: service.status().rejected.can_bus.error_frames == 1, 5.0)
        assert FaultKind.BUS_ERROR not in raised[raised.index(FaultKind.BUS_ERROR) + 1 :], raised  # only the long failure
        bus_counters = service.status().rejected.can_bus
        assert bus_counters.error_frames == 1 and bus_counters.reopens == 1 and bus_counters.receive_errors == 1
        assert until(lambda: service.status().rejected.can_send_errors == actuators.send_errors > 0, 5.0)
        stall_ns = time.monotonic_ns()
        buses[-1].stall_s = 0.3  # a receive that blocks the loop: its own record of its gaps has it
        assert until(lambda: buses[-1].stall_s == 0.0 and service.stats.last_tick_ns > stall_ns + 300_000_000, 10.0)
        assert 0.3 <= longest_gap_s(service.stats, stall_ns) < HELD_S, list(service.stats.stalls)[-3:]
        service.requests.stop()
        t.join(30)
    finally:
        service.requests.stop()
        t.join(30)
        player.stop()
        runner.stop()
        sim_bus.shutdown()
        log.stream.close()
        notifier.close()
        sock.close()
    assert not t.is_alive()
    assert_never_held(service.stats, start, service.stats.last_tick_ns)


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


def test_tvc_run_with_json_prints_a_final_summary(tmp_path):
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
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    # the faults in force at the stop, by name: none, or silent legs if the host starved the simulator in this
    # process just then (a run that stopped with faults once crashed printing them: FaultKind is no JSON)
    assert out["exit"] == 0 and out["state"] == "stopped" and set(out["faults"]) <= {"silent"}, out
    assert out["late_ticks"] <= out["ticks"] and out["resyncs"] <= out["late_ticks"]
    assert_ticked(out["ticks"], 1.5, 200.0)  # 1.5 s at 200 Hz, then the stop (neutral, disable)
    # the service's own CPU at the end: the loop's per tick over its ring, the simulator's thread apart
    cpu = out["cpu"]
    assert 0 < cpu["tick_us"]["median_us"] <= cpu["tick_us"]["p99_us"] <= cpu["tick_us"]["max_us"]
    assert cpu["tick_us"]["median_us"] < 5000.0 and 1 <= cpu["tick_us"]["n"] <= min(1000, out["ticks"])
    names = {t["name"] for t in cpu["threads"]}
    assert {"loop", "firmware_sim", "script"} <= names and 0.0 < cpu["simulator_share"] < 1.1


def test_tvc_run_with_sim_takes_the_simulator_inputs(tmp_path):
    """The simulator's inputs on `tvc run`'s command line reach it (a real-time run: not beside the parallel tests)."""
    r = subprocess.run([sys.executable,
        "-m", "tvc", "run", "--with-sim", "--no-mavlink", "--duration-s", "1", "--json",
        "--thrust", "0:200,0.5:100", "--extra-load", "coulomb:2:30", "--extra-load", "lateral:-20:-15@0.5",
    ], capture_output=True, text=True, timeout=120, cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in r.stderr.splitlines() if line.startswith("{")]
    options = "--thrust 0:200,0.5:100 --extra-load coulomb:2:30 --extra-load lateral:-20:-15@0.5"
    assert [e["options"] for e in events if e["event"] == "sim_inputs"] == [options]
    # the onset, when the simulator's clock laid it on, as a monotonic instant (issue 25.2's bench times from it)
    applied = [e for e in events if e["event"] == "extra_load_applied"]
    assert [e["item"] for e in applied] == ["lateral:-20:-15"] and applied[0]["onset_mono_ns"] > 0, applied
    assert set(json.loads(r.stdout.strip().splitlines()[-1])["faults"]) <= {"silent"}  # as in the test above


BLOCK_MATPLOTLIB = "import sys; sys.modules['matplotlib'] = None; from tvc.tools.cli import main; sys.exit(main(sys.argv[1:]))"


def test_the_service_does_not_need_the_plot_extra(tmp_path):
    """`pip install tvc` has no matplotlib: the driver runs, and the plotting commands name the extra."""
    run = subprocess.run(
        [sys.executable, "-c", BLOCK_MATPLOTLIB, "run", "--with-sim", "--no-mavlink", "--duration-s", "0.5", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.strip().splitlines()[-1])["state"] == "stopped"
    plot = subprocess.run(
        [sys.executable, "-c", BLOCK_MATPLOTLIB, "analyze", "--out", str(tmp_path / "a")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert plot.returncode == 1
    assert "pip install 'tvc[plot]'" in plot.stderr and "Traceback" not in plot.stderr
