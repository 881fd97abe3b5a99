"""The load feedforward over vcan: steps and the reach's edge through the whole stack (issue 16.1).

`tvc sim` and `tvc run` (the feedforward on) as separate processes on vcan0; in this process a pymavlink
autopilot flies tilt steps and a 30°/s rate stream into the reach's edge, each until the driver's attitude
report shows it there. Asserted is what holds on any host: the gains read from the actuators over the bus,
the feedforward's offsets in every active tick's recorded status (within their bound), every target inside the
stroke, each step reached and the rate stream stopped at the reach's edge. The figures of these manoeuvres
(overshoot, settling, past the edge) are virtual time's: tests/unit/control/test_stack_figures.py and
test_load_feedforward.py (docs/model-in-the-loop.md, "Over vcan").
"""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.support.processes import tvc_argv
from tvc.config import load_config
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.io.recorder import read
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

pytestmark = pytest.mark.vcan
NAN = math.nan

# (pitch°, yaw°) asked over MAVLink, each held until the attitude report is within REACHED_DEG of it
STEPS = [(8.0, 0.0), (0.0, 8.0), (-6.0, -6.0)]
EDGE = (30.0, 0.0)  # a rate stream, °/s, into the reach's edge
REACHED_DEG = 1.0
WAIT_S = 30.0  # for each manoeuvre: generous, the guest's speed is the host's


class Autopilot:
    """Heartbeats and a 50 Hz GIMBAL_DEVICE_SET_ATTITUDE stream: ("hold", pitch°, yaw°) or ("rate", pitch°/s, yaw°/s);
    the driver's attitude reports as they come."""

    def __init__(self, mport: int) -> None:
        self.ap = mavlink2_connection(f"udpout:127.0.0.1:{mport}", 1, 1)
        self.mode: tuple[str, float, float] = ("hold", 0.0, 0.0)
        self.attitude = (NAN, NAN)  # (pitch°, yaw°) of the newest GIMBAL_DEVICE_ATTITUDE_STATUS
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        last_hb = last_req = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now - last_hb > 1.0:
                last_hb = now
                self.ap.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)
            if now - last_req > 1.0 and math.isnan(self.attitude[0]):
                last_req = now
                self.ap.mav.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, 283, 0, 0, 0, 0, 0, 0)
            kind, a, b = self.mode
            if kind == "rate":
                self.ap.mav.gimbal_device_set_attitude_send(1, 154, 0, [NAN] * 4, 0.0, math.radians(a), math.radians(b))
            else:
                q = list(quaternion_from_euler(0.0, math.radians(a), math.radians(b)))
                self.ap.mav.gimbal_device_set_attitude_send(1, 154, 0, q, NAN, NAN, NAN)
            end = time.monotonic() + 0.02
            while (rem := end - time.monotonic()) > 0:
                m = self.ap.recv_match(type="GIMBAL_DEVICE_ATTITUDE_STATUS", blocking=True, timeout=rem)
                if m is not None and not math.isnan(m.q[0]):
                    _, p, y = euler_from_quaternion(tuple(m.q))
                    self.attitude = (math.degrees(p), math.degrees(y))

    def reach(self, pitch_deg: float, yaw_deg: float, timeout_s: float = WAIT_S) -> bool:
        """Hold (pitch°, yaw°) until the attitude report is within REACHED_DEG of it (True) or the timeout."""
        self.mode = ("hold", pitch_deg, yaw_deg)
        return self.until(lambda p, y: math.hypot(p - pitch_deg, y - yaw_deg) <= REACHED_DEG, timeout_s)

    def until(self, pred, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not pred(*self.attitude):
            if time.monotonic() >= end:
                return False
            time.sleep(0.02)
        return True

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.ap.close()


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def test_steps_and_the_reach_edge_with_the_feedforward_over_vcan(vcan, tmp_path: Path, capsys):
    cfg = load_config(overrides={"control": {"load_feedforward": True}})
    mport = _free_udp_port()
    conf = tmp_path / "vehicle.toml"
    conf.write_text(
        f'[telemetry]\nzenoh_enabled = false\nrecord_dir = "{tmp_path / "rec"}"\n'
        f'[mavlink]\nconnection = "udpin:127.0.0.1:{mport}"\nstate_dir = "{tmp_path / "state"}"\n'
        "[control]\nload_feedforward = true\n"
    )
    procs: dict[str, subprocess.Popen] = {}
    autopilot = None
    flown: dict[str, float | None] = {}
    try:
        with (tmp_path / "sim.log").open("w") as sim_log, (tmp_path / "run.log").open("w") as run_log:
            procs["sim"] = subprocess.Popen(tvc_argv(["sim", "--interface", "socketcan", "--channel", vcan]), stderr=sim_log)
            cmd = ["run", "--config", str(conf), "--interface", "socketcan", "--channel", vcan]
            procs["run"] = subprocess.Popen(tvc_argv(cmd), stderr=run_log)
        autopilot = Autopilot(mport)
        assert autopilot.reach(0.0, 0.0, 60), (tmp_path / "run.log").read_text()[-2000:]
        t_start = time.monotonic_ns()
        for pitch, yaw in STEPS:
            t0 = time.monotonic()
            reached = autopilot.reach(pitch, yaw)
            flown[f"step {pitch:g},{yaw:g}"] = round(time.monotonic() - t0, 2) if reached else None
            assert reached, (flown, autopilot.attitude)
            assert autopilot.reach(0.0, 0.0), (flown, autopilot.attitude)
        edge_ns = time.monotonic_ns()
        t0 = time.monotonic()
        autopilot.mode = ("rate", *EDGE)
        # pitch grows at 30°/s until the limiter stops it at the reach's edge (17.1° along pitch): the report within
        # 0.6° of it
        at_edge = autopilot.until(lambda p, y: p >= 16.5, WAIT_S)
        flown["edge"] = round(time.monotonic() - t0, 2) if at_edge else None
        assert at_edge, (flown, autopilot.attitude)
        stop_ns = time.monotonic_ns()
        assert autopilot.reach(0.0, 0.0), (flown, autopilot.attitude)
        t_end = time.monotonic_ns()
        procs["run"].send_signal(signal.SIGTERM)
        assert procs["run"].wait(30) == 0
    finally:
        if autopilot is not None:
            autopilot.close()
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
    rec = read(sorted((tmp_path / "rec").glob("*.mcap")))
    states = [s for _, s in rec.messages["/tvc/state"] if t_start <= s["stamp_ns"] < t_end and s["state"] == "active"]
    with capsys.disabled():
        print(f"\n[report] feedforward over vcan: reached after (s) {flown}; {len(states)} active states recorded")
    assert len(states) > 20
    ff = [s["feedforward"] for s in states]
    assert all(f is not None for f in ff)  # the feedforward ran in every active tick recorded
    assert all(src == "read" for f in ff for src in f["gains_source"]), {tuple(f["gains_source"]) for f in ff}  # over CAN
    bound = cfg.control.feedforward_offset_max_mm
    assert max(abs(x) for f in ff for x in f["offsets_mm"]) <= bound + 1e-9
    assert any(abs(x) > 0.01 for f in ff for x in f["offsets_mm"])  # offsets, not zeros
    lim = cfg.limits
    targets = [x for s in states for x in s["legs_target_mm"]]
    assert lim.stroke_min_mm <= min(targets) and max(targets) <= lim.stroke_max_mm
    edge = [s for s in states if edge_ns <= s["stamp_ns"] < stop_ns]
    assert any(s["limited"]["at_limit"] for s in edge)  # the limiter stopped the stream at the reach's edge
