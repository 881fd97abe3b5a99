"""Supervised adapters in a running service (real threads, the simulator in process, a real notify socket, a
pymavlink ground station on loopback): each adapter's cycle made to raise, or to block, and what follows.

The critical ones (the MAVLink device, the CAN side) latch their fault, take the thruster to neutral while the
setpoints still ask for 8°, and withhold the WATCHDOG; the others (Zenoh's publisher and its queryables, the
recorder, the live view's thread and its server process, the script player) are reported (the fault event, the
log, a STATUSTEXT, the supervisor's counters in the status) and restarted: a new instance whose thread makes
progress. Bounds fixed and generous (the wedge bound is 1 s here; every wait returns when its event comes).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_service import drain, notify_socket, watchdogs
from tests.support.waits import until
from tvc.config import load_config
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import FaultCleared, FaultRaised
from tvc.faults import FaultAction, FaultKind
from tvc.io.log import EventLog
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.io.notify import Notifier
from tvc.io.zenoh_pub import query
from tvc.service.app import build
from tvc.tools.demo_flight import script as demo_script

WEDGE_S = 1.0
FOUND_S = 10.0  # a fault raised within this of the injection (1 s wedge + 0.1 s polls, on a busy host)
RESTART_S = 15.0  # restarted and sound within this
NEUTRAL_DEG = 1.0
HOLD_DEG = 8.0


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def free_tcp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Station:
    """A ground station: heartbeats to the device (so that it sends to us), STATUSTEXTs collected."""

    def __init__(self, port: int) -> None:
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", 255, 190)
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.5
                self.c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            msg = self.c.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
            if msg is not None:
                self.texts.append(msg.text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.c.close()


class Running:
    """`tvc run --with-sim` in this process: MAVLink on a free port, Zenoh on a free one, the recorder and
    (``foxglove``) the live view, the notify socket ours, the fault events kept; the setpoints from ``script``, or
    from the test."""

    def __init__(self, tmp_path, foxglove: bool = False, script: str | None = None) -> None:
        self.port = free_udp_port()
        self.script = script
        self.zenoh_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        overrides = {
            "mavlink": {"connection": f"udpin:127.0.0.1:{self.port}", "state_dir": str(tmp_path / "state")},
            "telemetry": {
                "record_dir": str(tmp_path / "rec"),
                "foxglove": "127.0.0.1:0" if foxglove else "",
                "zenoh_listen": [self.zenoh_endpoint],
            },
            "adapters": {"wedge_timeout_s": WEDGE_S, "restart_backoff_s": 0.2, "restart_backoff_max_s": 1.6},
        }
        self.cfg = load_config(overrides=overrides)
        self.log_path = tmp_path / "tvc.log"
        self.log_file = open(self.log_path, "a")
        self.sock, path = notify_socket(tmp_path)
        self.built = build(
            self.cfg, with_sim=True, script=None if script is None else demo_script(script), log=EventLog("tvc", self.log_file)
        )
        self.service = self.built.service
        self.service.notifier = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "200000"})
        self.supervision = self.service.supervision
        assert self.supervision is not None
        self.events: list[FaultRaised | FaultCleared] = []
        self.service.add_sink(
            lambda now, status, events: self.events.extend(e for e in events if isinstance(e, (FaultRaised, FaultCleared)))
        )
        self.thread = threading.Thread(target=self.service.run, daemon=True)
        self.station = Station(self.port)
        self._feeding = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)

    def _feed(self) -> None:
        """Without a script, the test's own autopilot: α 8° (clear of the stroke's ends a starved host's stall
        reaches from a 20° circle), 20 setpoints a second."""
        while not self._feeding.wait(0.05):
            now = time.monotonic_ns()
            self.service.mailbox.put(Setpoint(SetpointMode.ANGLE, now, "test", math.radians(HOLD_DEG), 0.0))

    def __enter__(self) -> Running:
        if not self.script:
            self._feeder.start()
        self.thread.start()
        assert until(lambda: self.state() == "active", 30.0), self.state()
        return self

    def __exit__(self, *exc) -> None:
        self._feeding.set()
        self.station.close()
        self.service.requests.stop()
        self.thread.join(10)
        self.built.close()
        self.log_file.close()
        self.sock.close()
        self.service.notifier.close()

    def state(self) -> str | None:
        status = self.service.status()
        return None if status is None else status.state.value

    def tilt_deg(self) -> float:
        status = self.service.status()
        est = None if status is None else status.estimate
        return math.nan if est is None else math.hypot(est.alpha_deg, est.beta_deg)

    def raised(self, kind: FaultKind, adapter: str) -> FaultRaised | None:
        return next((e for e in list(self.events) if isinstance(e, FaultRaised) and (e.kind, e.adapter) == (kind, adapter)), None)

    def cleared(self, kind: FaultKind, adapter: str) -> bool:
        return any(isinstance(e, FaultCleared) and (e.kind, e.adapter) == (kind, adapter) for e in list(self.events))

    def logged(self, event: str, adapter: str) -> list[dict]:
        self.log_file.flush()
        lines = [json.loads(line) for line in self.log_path.read_text().splitlines() if line.startswith("{")]
        return [r for r in lines if r.get("event") == event and r.get("adapter") == adapter]

    def adapter(self, name: str):
        status = self.service.status()
        sup = None if status is None or status.io is None else status.io.supervisor
        return None if sup is None else next((a for a in sup.adapters if a.name == name), None)


def boom() -> None:
    raise RuntimeError("injected")


def blocked(gate: threading.Event):
    return lambda: gate.wait(60.0) and None


def holding(run: Running) -> None:
    assert until(lambda: abs(run.tilt_deg() - HOLD_DEG) < 1.0, 20.0), run.tilt_deg()


def assert_neutral_and_watchdog_withheld(run: Running, kind: FaultKind, adapter: str) -> None:
    assert until(lambda: run.raised(kind, adapter), FOUND_S), run.events
    ev = run.raised(kind, adapter)
    assert ev is not None and ev.action == FaultAction.NEUTRAL and ev.detail.startswith(f"{adapter}: ")
    # the supervisor publishes the fault, then writes its log line
    assert until(lambda: run.logged(kind.value, adapter), 2.0), f"no {kind.value} log line for {adapter}"
    assert until(lambda: run.tilt_deg() < NEUTRAL_DEG, 10.0), run.tilt_deg()  # the setpoints still ask for 8°
    assert run.state() == "active" and run.service.status().setpoint_fresh
    drain(run.sock)
    assert watchdogs(run.sock, 1, 1.0) == 0  # systemd restarts it (Restart=on-watchdog)
    adapter_view = run.adapter(adapter)
    assert adapter_view is not None and adapter_view.critical and adapter_view.state == kind.value.removeprefix("adapter_")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread that dies
def test_the_mavlink_device_dead_goes_neutral_and_withholds_the_watchdog_then_the_can_side_wedged(tmp_path):
    with Running(tmp_path) as run:
        device = run.built.mavlink
        assert device is not None
        holding(run)
        assert watchdogs(run.sock, 3, 5.0) == 3
        device._beat = boom  # its next cycle raises: the thread ends
        assert until(lambda: not device.health().alive, FOUND_S)
        assert device.health().error == "RuntimeError: injected"
        assert_neutral_and_watchdog_withheld(run, FaultKind.ADAPTER_DEAD, "mavlink")
        # the CAN side blocks the loop for twice the bound
        actuators = run.service.actuators
        original = actuators.receive_until
        gate = threading.Event()

        def stuck(deadline_ns, now_ns):
            actuators.receive_until = original
            gate.wait(2 * WEDGE_S)
            return original(deadline_ns, now_ns)

        actuators.receive_until = stuck
        assert until(lambda: run.logged("adapter_wedged", "can"), FOUND_S)  # the supervisor's thread saw it
        assert until(lambda: run.raised(FaultKind.ADAPTER_WEDGED, "can"), FOUND_S)  # and the step, once the loop runs
        assert run.raised(FaultKind.ADAPTER_WEDGED, "can").action == FaultAction.NEUTRAL
        assert watchdogs(run.sock, 1, 1.0) == 0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread that dies
def test_the_can_side_dead_goes_neutral_and_withholds_the_watchdog_then_the_mavlink_device_wedged(tmp_path):
    with Running(tmp_path) as run:
        holding(run)
        assert watchdogs(run.sock, 3, 5.0) == 3
        actuators = run.service.actuators
        original = actuators.receive_until

        def raising(deadline_ns, now_ns):
            actuators.receive_until = original
            raise RuntimeError("injected")

        actuators.receive_until = raising  # caught by the loop: the CAN side is dead, its bus reopened
        assert until(lambda: not actuators.health().alive, FOUND_S)
        assert_neutral_and_watchdog_withheld(run, FaultKind.ADAPTER_DEAD, "can")
        assert run.raised(FaultKind.ADAPTER_DEAD, "can").detail == "can: RuntimeError: injected"
        device = run.built.mavlink
        assert device is not None
        gate = threading.Event()
        device._beat = blocked(gate)
        try:
            assert until(lambda: run.raised(FaultKind.ADAPTER_WEDGED, "mavlink"), FOUND_S), run.events
            assert run.raised(FaultKind.ADAPTER_WEDGED, "mavlink").action == FaultAction.NEUTRAL
            assert until(lambda: run.logged("adapter_wedged", "mavlink"), 2.0)  # logged after it is published
        finally:
            gate.set()


def fail_and_restart(run: Running, name: str, kind: FaultKind, gates: list[threading.Event]) -> None:
    """Make the adapter's current instance raise (dead) or block (wedged) in its cycle; it is reported, then
    restarted: a new instance, alive, making progress, and the fault cleared."""
    slot = run.supervision.slot(name)
    assert slot is not None
    old = slot.current
    t0 = time.monotonic()
    if kind == FaultKind.ADAPTER_DEAD:
        old._beat = boom
    else:
        gates.append(gate := threading.Event())
        old._beat = blocked(gate)
    assert until(lambda: run.raised(kind, name), FOUND_S), (name, kind, run.events)
    found_s = time.monotonic() - t0
    ev = run.raised(kind, name)
    assert ev.action == FaultAction.REPORT and ev.detail.startswith(f"{name}: ")
    assert until(lambda: run.logged(kind.value, name), 2.0)  # logged after it is published
    assert until(lambda: slot.current is not old and run.cleared(kind, name), RESTART_S), (name, kind)
    new = slot.current
    first = new.health().progress_ns
    assert until(lambda: new.health().alive and new.health().progress_ns > first, 5.0), new.health()
    assert run.logged("adapter_restarted", name)
    assert until(lambda: (view := run.adapter(name)) is not None and view.state == "ok", 5.0)
    total_s = time.monotonic() - t0
    print(f"[report] {name} {kind.value}: the fault event after {found_s:.2f} s, restarted and sound after {total_s:.2f} s")
    run.events.clear()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the threads that die
def test_the_other_adapters_are_reported_and_restarted_after_an_exception_and_a_wedge(tmp_path):
    with Running(tmp_path, foxglove=True, script="circle") as run:
        sup = run.supervision
        assert sup is not None
        gates = []
        try:
            for name in ("zenoh", "mcap", "foxglove", "script"):
                for kind in (FaultKind.ADAPTER_DEAD, FaultKind.ADAPTER_WEDGED):
                    fail_and_restart(run, name, kind, gates)
            # the queryables: a handler that raises is survived (its error kept and counted), one that blocks
            # wedges the Zenoh adapter, which is restarted
            zslot = sup.slot("zenoh")
            pub = zslot.current
            errors = pub.health().errors
            key = f"{run.cfg.telemetry.key_prefix}/query/state"
            pub._state = boom
            assert query(run.cfg.telemetry, (run.zenoh_endpoint,), key, 5.0) == []  # no reply: the handler raised
            assert pub.health().errors == errors + 1 and pub.health().error == "RuntimeError: injected"
            assert pub.health().alive and run.raised(FaultKind.ADAPTER_DEAD, "zenoh") is None
            assert until(lambda: run.service.status().io.zenoh.handler_errors >= 1, 5.0)
            gates.append(gate := threading.Event())
            pub._state = lambda: gate.wait(60.0) and {}
            asking = threading.Thread(target=query, args=(run.cfg.telemetry, (run.zenoh_endpoint,), key, 10.0), daemon=True)
            asking.start()
            assert until(lambda: run.raised(FaultKind.ADAPTER_WEDGED, "zenoh"), FOUND_S), run.events
            assert until(lambda: zslot.current is not pub and run.cleared(FaultKind.ADAPTER_WEDGED, "zenoh"), RESTART_S)
            gate.set()
            run.events.clear()
            # the live view's server process killed: the Foxglove adapter is dead, and restarted
            slot = sup.slot("foxglove")
            old = slot.current
            os.kill(old.pid, signal.SIGKILL)
            assert until(lambda: run.raised(FaultKind.ADAPTER_DEAD, "foxglove"), FOUND_S), run.events
            assert "server process exited" in run.raised(FaultKind.ADAPTER_DEAD, "foxglove").detail
            assert until(lambda: slot.current is not old and slot.current.health().alive, RESTART_S)
            assert until(lambda: run.cleared(FaultKind.ADAPTER_DEAD, "foxglove"), RESTART_S)
            # reported over MAVLink too, and nothing of this touched the thruster or systemd's watchdog
            texts = list(run.station.texts)
            for name in ("zenoh", "mcap", "foxglove", "script"):
                assert f"TVC adapter dead: {name}: RuntimeError: injected"[:50] in texts, texts
                assert any(t.startswith(f"TVC adapter wedged: {name}: no progress") for t in texts), texts
            assert watchdogs(run.sock, 3, 5.0) == 3
            views = {a.name: a for a in run.service.status().io.supervisor.adapters}
            assert {n: views[n].restarts for n in ("zenoh", "mcap", "script")} == {"zenoh": 3, "mcap": 2, "script": 2}
            assert views["foxglove"].restarts == 3 and views["mavlink"].critical and not views["zenoh"].critical
            assert views["mavlink"].state == views["can"].state == "ok" and not run.service.status().io.supervisor.critical_lost
        finally:
            for gate in gates:
                gate.set()
