"""``tvc demo``: the whole product on one machine, with nothing but the project installed.

Simulated actuators, the driver, a scripted autopilot speaking MAVLink over UDP on loopback (discovery,
then ``demo_script``: the paper's circle α = (π/9)·sin t, β = (π/9)·cos t, a few steps, a link loss and the recovery), an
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TextIO

from tvc.config import Config, load_config
from tvc.control.setpoint import ScriptedSource
from tvc.io.can_adapter import send_once
from tvc.io.demo_links import LoopbackRouter
from tvc.io.log import EventLog
from tvc.protocol.codec import Codec, SimLoad, SimLoadQuantity
from tvc.tools.demo_autopilot import ScriptedAutopilot
from tvc.tools.demo_flight import demo_script


@dataclass(frozen=True)
class LoadEvent:
    """A load the demo changes on the simulated plant (a SimLoad frame) at a time of the script."""

    at_s: float
    quantity: SimLoadQuantity
    value_n: float
    label: str


def demo_load_events(flight: ScriptedSource, cfg: Config) -> tuple[LoadEvent, ...]:
    """The propeller slows as the steps begin (the load monitor's thrust estimate follows it), and a rope
    catches the duct 1 s into the last neutral hold, a pose the detector has seen before: a duct-fouling
    finding, reported (its default action) and not acted on."""
    steps = flight.steps
    thrust_n = 0.6 * cfg.platform.thrust_n
    return (
        LoadEvent(
            steps[1].until_s,
            SimLoadQuantity.THRUST,
            thrust_n,
            f"the propeller slows: thrust {cfg.platform.thrust_n:g} → {thrust_n:g} N",
        ),
        LoadEvent(steps[-2].until_s + 1.0, SimLoadQuantity.LATERAL_I, 30.0, "a rope catches the duct: 30 N lateral"),
    )


def _free_port(kind: int) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def native_vcan(channel: str = "vcan0") -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    if Path(f"/sys/class/net/{channel}").exists():
        return True
    if os.geteuid() != 0:
        return False
    subprocess.run(["modprobe", "vcan"], capture_output=True)
    ok = subprocess.run(["ip", "link", "add", "dev", channel, "type", "vcan"], capture_output=True).returncode == 0
    return ok and subprocess.run(["ip", "link", "set", "up", channel], capture_output=True).returncode == 0


def run_demo(
    out: Path,
    duration_s: float | None = None,
    config: Path | None = None,
    as_json: bool = False,
    foxglove: str | None = None,
    protocol: str | None = None,
) -> int:
    """``protocol``: the actuators' ("dbc", "cia402"; None: the configuration's)."""
    from tvc.io.recorder import read
    from tvc.tools.review import plots, render_text, summarize

    def say(*parts: object, file: TextIO | None = None, flush: bool = False) -> None:
        """Progress and the text summary; with as_json they go to stderr and stdout carries only the JSON."""
        print(*parts, file=file or (sys.stderr if as_json else sys.stdout), flush=flush)

    out.mkdir(parents=True, exist_ok=True)
    flight = demo_script()
    scale = (duration_s / flight.duration_s) if duration_s else 1.0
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
    say(f"tvc demo: {route}")
    say(f"  MAVLink udp 127.0.0.1:{mav_port}, Zenoh router tcp/127.0.0.1:{zenoh_port}, recording in {rec_dir}")
    router = LoopbackRouter(zenoh_port)
    overrides = {
        "telemetry": {
            "zenoh_mode": "client",
            "zenoh_connect": [f"tcp/127.0.0.1:{zenoh_port}"],
            "record_dir": str(rec_dir),
            **({"foxglove": foxglove} if foxglove is not None else {}),
        },
        "mavlink": {"connection": f"udpin:127.0.0.1:{mav_port}", "state_dir": str(out / "state")},
        "control": {"load_monitor": True},
        **({"actuators": {"protocol": protocol}} if protocol is not None else {}),
    }
    cfg = load_config(config, overrides=overrides)
    events = list(demo_load_events(flight, cfg))
    codec = Codec.from_file()
    sim_bus = ("socketcan", "vcan0") if vcan else None
    procs: list[subprocess.Popen] = []
    built = None
    service_end: dict[str, object] | None = None  # the in-process driver's end (tvc run --json's summary)
    thread = None
    live_counters = None
    logs = (out / "tvc.log").open("w")
    try:
        if vcan:
            override_file = out / "demo.toml"
            override_file.write_text(_toml(overrides))
            procs.append(
                subprocess.Popen(
                    [*_SIM, "--protocol", cfg.actuators.protocol],
                    stderr=logs,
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
            sim_bus = built.sim_bus
            thread = threading.Thread(target=built.service.run, daemon=True)
            thread.start()
        if cfg.telemetry.foxglove:
            live = built.foxglove if built else None
            url = f"ws://{live.host}:{live.port}" if live else f"ws://{cfg.telemetry.foxglove} (the service's log has the port)"
            say(f"  live view: {url} (Foxglove or Lichtblick: Open connection, Foxglove WebSocket)", flush=True)
        ap = ScriptedAutopilot(mav_port, flight, scale).start()
        t0 = time.monotonic()
        last_print = 0.0
        while not ap.done:
            time.sleep(0.1)
            now = time.monotonic()
            if now - last_print >= 1.0:
                last_print = now
                if ap.info is None:
                    say(f"  [{now - t0:5.1f} s] discovering the gimbal device (MAV_CMD_REQUEST_MESSAGE 283)", flush=True)
                    if now - t0 > 30:
                        say("tvc demo: the gimbal device did not answer in 30 s; see tvc.log", file=sys.stderr)
                        return 1
                else:
                    t = now - ap.started_s if ap.started_s else 0.0
                    say(f"  [{t:5.1f} / {ap.duration_s:4.1f} s] {ap.phase}", flush=True)
            script_s = (now - ap.started_s) / scale if ap.started_s else -1.0
            while events and sim_bus is not None and script_s >= events[0].at_s:
                ev = events.pop(0)
                send_once(*sim_bus, [codec.encode(SimLoad(ev.quantity, ev.value_n))])
                say(f"  [{now - ap.started_s:5.1f} s] simulator: {ev.label}", flush=True)
        ap.stop()
    finally:
        if built is not None and thread is not None:
            live_counters = built.foxglove.snapshot() if built.foxglove is not None else None
            built.service.requests.stop()
            thread.join(10)
            built.close()
            from tvc.tools.cli import service_summary

            service_end = service_summary(built.service, 0, None, None)
        for p in procs[::-1]:
            p.send_signal(signal.SIGTERM)
            p.wait(15)
        router_counts = dict(router.counts)
        router.close()
        logs.close()
    files = sorted(rec_dir.glob("*.mcap"))
    rec = read(files)
    summary = summarize(rec)
    written = plots(rec, out / "demo.png", (cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm))
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    say()
    say(render_text(summary))
    say()
    if ap.info is not None:
        say(
            f"MAVLink: gimbal found; pitch {math.degrees(ap.info.pitch_min):.1f}..{math.degrees(ap.info.pitch_max):.1f}°, "
            f"yaw {math.degrees(ap.info.yaw_min):.1f}..{math.degrees(ap.info.yaw_max):.1f}°; {ap.status_count} attitude "
            f"status messages; STATUSTEXT: {'; '.join(ap.texts) or 'none'}"
        )
    say("Zenoh: " + ", ".join(f"{k} {v}" for k, v in sorted(router_counts.items())))
    if live_counters is not None:
        say("Foxglove live view: " + ", ".join(f"{k} {v}" for k, v in asdict(live_counters).items()))
    say("\n".join(f"{k.replace('_', ' ')}: {v}" for k, v in written.items()))
    say(f"summary: {out / 'summary.json'}\nlog: {out / 'tvc.log'}")
    if as_json:
        paths = {k: str(v) for k, v in written.items()}
        print(json.dumps({"summary": summary, **paths, "log": str(out / "tvc.log"), "service": service_end}, default=str))
    return 0


_SIM = (sys.executable, "-m", "tvc", "sim", "--interface", "socketcan", "--channel", "vcan0")


def _toml(d: dict) -> str:
    lines = []
    for section, values in d.items():
        lines.append(f"[{section}]")
        for k, v in values.items():
            lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"
