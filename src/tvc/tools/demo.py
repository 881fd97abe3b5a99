"""``tvc demo``: the whole product on one machine, with nothing but the project installed.

Simulated actuators, the driver, a scripted autopilot speaking MAVLink over UDP on loopback (discovery,
then the paper's circle α = (π/9)·sin t, β = (π/9)·cos t, a few steps, a link loss and the recovery), an
MCAP recording, telemetry on a local Zenoh router (loopback, no multicast), and at the end the review
summary and its plot. With native vcan the simulator and the driver run as separate processes on vcan0;
otherwise in this process on python-can's virtual bus. It says which.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tvc.config import load_config
from tvc.io.log import EventLog


@dataclass(frozen=True)
class Phase:
    name: str
    seconds: float
    kind: str  # "hold", "circle", "silence"
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0


PHASES = (
    Phase("neutral", 2.0, "hold"),
    Phase("paper circle α=(π/9)sin t, β=(π/9)cos t (clamped to the reachable set)", 4 * math.pi, "circle"),
    Phase("step: pitch +10°", 3.0, "hold", 10.0, 0.0),
    Phase("step: yaw -12°", 3.0, "hold", 0.0, -12.0),
    Phase("step: pitch -8°, yaw +8°", 3.0, "hold", -8.0, 8.0),
    Phase("link loss: the autopilot goes quiet", 3.0, "silence"),
    Phase("link back: pitch +6°, yaw +6°", 3.0, "hold", 6.0, 6.0),
    Phase("neutral", 2.0, "hold"),
)


def _free_port(kind: int) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def native_vcan(channel: str = "vcan0") -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()  # type: ignore[attr-defined]
    except (OSError, AttributeError):
        return False
    if Path(f"/sys/class/net/{channel}").exists():
        return True
    if os.geteuid() != 0:
        return False
    subprocess.run(["modprobe", "vcan"], capture_output=True)
    ok = subprocess.run(["ip", "link", "add", "dev", channel, "type", "vcan"], capture_output=True).returncode == 0
    return ok and subprocess.run(["ip", "link", "set", "up", channel], capture_output=True).returncode == 0


class Router:
    """A Zenoh router on loopback in this process (multicast scouting off)."""

    def __init__(self, port: int) -> None:
        import zenoh

        c = zenoh.Config()
        c.insert_json5("mode", '"router"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.session = zenoh.open(c)
        sc = zenoh.Config()
        sc.insert_json5("mode", '"client"')
        sc.insert_json5("scouting/multicast/enabled", "false")
        sc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.client = zenoh.open(sc)
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self.sub = self.client.declare_subscriber("auv/tvc/**", self._on)

    def _on(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self._lock:
            key = str(sample.key_expr)
            self.counts[key] = self.counts.get(key, 0) + 1

    def close(self) -> None:
        self.sub.undeclare()
        self.client.close()
        self.session.close()


class Autopilot(threading.Thread):
    """ArduSub's mount driver in a nutshell: discover the gimbal, then stream GIMBAL_DEVICE_SET_ATTITUDE at 50 Hz."""

    def __init__(self, port: int, phases: tuple[Phase, ...], scale: float) -> None:
        super().__init__(name="autopilot", daemon=True)
        from pymavlink.dialects.v20 import common as mav

        from tvc.io.mavlink_device import mavlink2_connection

        self.mav = mav
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", 1, 1)
        self.phases = phases
        self.scale = scale
        self.info = None
        self.texts: list[str] = []
        self.status_count = 0
        self.last_failure = 0
        self.phase = "discovery"
        self.started = 0.0
        self.done = threading.Event()

    def run(self) -> None:
        mav = self.mav
        last_hb = last_req = 0.0
        t_end = None
        seq = [(p, p.seconds * self.scale) for p in self.phases]
        while not self.done.is_set():
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self.c.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)
            if self.info is None and now - last_req >= 1.0:
                last_req = now
                self.c.mav.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, 283, 0, 0, 0, 0, 0, 0)
            if self.info is not None:
                if t_end is None:
                    self.started = now
                    t_end = now + sum(d for _, d in seq)
                t = now - self.started
                acc = 0.0
                for phase, dur in seq:
                    if t < acc + dur:
                        self.phase = phase.name
                        self._command(phase, t - acc)
                        break
                    acc += dur
                else:
                    self.phase = "finished"
                    self.done.set()
            end = time.monotonic() + 0.02
            while (remaining := end - time.monotonic()) > 0:
                m = self.c.recv_match(blocking=True, timeout=remaining)
                if m is None:
                    continue
                kind = m.get_type()
                if kind == "GIMBAL_DEVICE_INFORMATION":
                    self.info = m
                elif kind == "STATUSTEXT":
                    self.texts.append(m.text)
                elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                    self.status_count += 1
                    self.last_failure = m.failure_flags

    def _command(self, phase: Phase, t: float) -> None:
        from tvc.mechanism.gimbal_map import quaternion_from_euler

        if phase.kind == "silence":
            return
        if phase.kind == "circle":
            # α ↔ yaw, β ↔ pitch with the default mounting: the paper's circle in device angles
            pitch, yaw = math.pi / 9 * math.cos(t / self.scale), math.pi / 9 * math.sin(t / self.scale)
        else:
            pitch, yaw = math.radians(phase.pitch_deg), math.radians(phase.yaw_deg)
        nan = math.nan
        self.c.mav.gimbal_device_set_attitude_send(1, 154, 0, list(quaternion_from_euler(0.0, pitch, yaw)), nan, nan, nan)

    def close(self) -> None:
        self.done.set()
        self.join(2.0)
        self.c.close()


def run_demo(out: Path, duration_s: float | None = None, config: Path | None = None, foxglove: str | None = None) -> int:
    from tvc.tools.review import plot, read, render_text, summarize

    out.mkdir(parents=True, exist_ok=True)
    total = sum(p.seconds for p in PHASES)
    scale = (duration_s / total) if duration_s else 1.0
    mav_port = _free_port(socket.SOCK_DGRAM)
    zenoh_port = _free_port(socket.SOCK_STREAM)
    rec_dir = out / "recordings"
    for old in rec_dir.glob("*.mcap"):
        old.unlink()
    vcan = native_vcan()
    route = (
        "native vcan0, simulator and driver as separate processes"
        if vcan
        else "no SocketCAN here: simulator and driver in this process on python-can's virtual bus"
    )
    print(f"tvc demo: {route}")
    print(f"  MAVLink udp 127.0.0.1:{mav_port}, Zenoh router tcp/127.0.0.1:{zenoh_port}, recording in {rec_dir}")
    router = Router(zenoh_port)
    overrides = {
        "telemetry": {
            "zenoh_mode": "client",
            "zenoh_connect": [f"tcp/127.0.0.1:{zenoh_port}"],
            "record_dir": str(rec_dir),
            **({"foxglove": foxglove} if foxglove is not None else {}),
        },
        "mavlink": {"connection": f"udpin:127.0.0.1:{mav_port}", "state_dir": str(out / "state")},
    }
    cfg = load_config(config, overrides=overrides)
    procs: list[subprocess.Popen] = []
    built = None
    thread = None
    live_counters = None
    logs = (out / "tvc.io.log").open("w")
    try:
        if vcan:
            override_file = out / "demo.toml"
            override_file.write_text(_toml(overrides))
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "tvc", "sim", "--interface", "socketcan", "--channel", "vcan0"], stderr=logs
                )
            )
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "tvc",
                        "run",
                        "--config",
                        str(override_file),
                        "--interface",
                        "socketcan",
                        "--channel",
                        "vcan0",
                    ],
                    stderr=logs,
                )
            )
        else:
            from tvc.service.app import build

            built = build(cfg, with_sim=True, log=EventLog("tvc", logs))
            thread = threading.Thread(target=built.service.run, daemon=True)
            thread.start()
        if cfg.telemetry.foxglove:
            live = built.extras["foxglove"] if built else None
            url = f"ws://{live.host}:{live.port}" if live else f"ws://{cfg.telemetry.foxglove} (the service's log has the port)"
            print(f"  live view: {url} (Foxglove or Lichtblick: Open connection, Foxglove WebSocket)", flush=True)
        ap = Autopilot(mav_port, PHASES, scale)
        ap.start()
        t0 = time.monotonic()
        last_print = 0.0
        while not ap.done.is_set():
            time.sleep(0.1)
            now = time.monotonic()
            if now - last_print >= 1.0:
                last_print = now
                if ap.info is None:
                    print(f"  [{now - t0:5.1f} s] discovering the gimbal device (MAV_CMD_REQUEST_MESSAGE 283)", flush=True)
                    if now - t0 > 30:
                        print("tvc demo: the gimbal device did not answer in 30 s; see tvc.io.log", file=sys.stderr)
                        return 1
                else:
                    t = now - ap.started
                    print(f"  [{t:5.1f} / {total * scale:4.1f} s] {ap.phase}", flush=True)
        ap.close()
    finally:
        if built is not None and thread is not None:
            live_counters = built.extras["foxglove"].snapshot() if "foxglove" in built.extras else None
            built.service.requests.stop()
            thread.join(10)
            built.close()
        for p in procs[::-1]:
            p.send_signal(signal.SIGTERM)
            p.wait(15)
        router_counts = dict(router.counts)
        router.close()
        logs.close()
    files = sorted(rec_dir.glob("*.mcap"))
    rec = read(files)
    summary = summarize(rec)
    png = plot(rec, out / "demo.png", (cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm))
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print()
    print(render_text(summary))
    print()
    if ap.info is not None:
        print(
            f"MAVLink: gimbal found; pitch {math.degrees(ap.info.pitch_min):.1f}..{math.degrees(ap.info.pitch_max):.1f}°, "
            f"yaw {math.degrees(ap.info.yaw_min):.1f}..{math.degrees(ap.info.yaw_max):.1f}°; {ap.status_count} attitude "
            f"status messages; STATUSTEXT: {'; '.join(ap.texts) or 'none'}"
        )
    print("Zenoh: " + ", ".join(f"{k} {v}" for k, v in sorted(router_counts.items())))
    if live_counters is not None:
        print("Foxglove live view: " + ", ".join(f"{k} {v}" for k, v in live_counters.items()))
    print(f"plot: {png}\nsummary: {out / 'summary.json'}\nlog: {out / 'tvc.io.log'}")
    return 0


def _toml(d: dict) -> str:
    lines = []
    for section, values in d.items():
        lines.append(f"[{section}]")
        for k, v in values.items():
            lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"
