"""`tvc run` against `tvc sim`, separate processes on vcan, recorded by candump as a person would."""

import json
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from tests.support.loop_health import HELD_S, Window, starved
from tests.support.processes import start_tvc as start
from tests.support.processes import wait_for_line
from tvc.config import load_config
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import Codec, CodecError, Feedback, FirmwareState, GroupTarget

pytestmark = pytest.mark.vcan


def tail(path, lines=40):
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def read_candump(path, codec):
    """(timestamp, decoded) for every frame of a `candump -L` log that fits the protocol."""
    out = []
    for line in path.read_text().splitlines():
        ts, _, frame = line.split()
        aid, data = frame.split("#")
        try:
            out.append((float(ts.strip("()")), codec.decode(int(aid, 16), bytes.fromhex(data))))
        except CodecError:
            continue
    return out


def test_run_follows_a_script_over_vcan_and_stops_cleanly(vcan, tmp_path, capsys):
    cfg = load_config()
    codec = Codec.from_file()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(60)
    log = tmp_path / "candump.log"
    with log.open("w") as f:
        dump = subprocess.Popen(["candump", "-L", vcan], stdout=f)
    sim = start(["sim", "--interface", "socketcan", "--channel", vcan], tmp_path / "sim.log")
    run = None
    notes = []
    try:
        wait_for_line(tmp_path / "sim.log", '"started"')
        run = start(
            ["run", "--interface", "socketcan", "--channel", vcan, "--script", "circle"],
            tmp_path / "run.log",
            env={**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")},
        )
        while not any("READY=1" in n for n in notes):
            notes.append(sock.recv(1000).decode())
        time.sleep(10.0)
        run.send_signal(signal.SIGTERM)
        rc = run.wait(cfg.control.stop_timeout_s + 15)  # the guest's one CPU makes the teardown slow
        assert rc == 0, f"tvc run exited {rc}; the end of its log:\n{tail(tmp_path / 'run.log')}"
        sock.settimeout(0.5)
        try:
            while True:
                notes.append(sock.recv(1000).decode())
        except TimeoutError:
            pass
        time.sleep(0.5)
    finally:
        for p in (run, sim, dump):
            if p is not None and p.poll() is None:
                p.terminate()
            if p is not None:
                p.wait(10)
        sock.close()
    events = [json.loads(line) for line in (tmp_path / "run.log").read_text().splitlines()]
    faults = [(e["kind"], e.get("leg"), e["detail"]) for e in events if e["event"] == "fault"]  # no leg: the whole service
    # the guest's starved loop may see an actuator silent for a moment: reported, not judged
    report = f"[report] tvc run over vcan: {len(faults)} faults {sorted({k for k, _, _ in faults})}"
    assert any("STOPPING=1" in n for n in notes)
    frames = read_candump(log, codec)
    targets = [(ts, m.lengths_mm) for ts, m in frames if isinstance(m, GroupTarget)]
    t = np.array([ts for ts, _ in targets])
    legs = np.array([L for _, L in targets])
    stopped = next(e for e in events if e["event"] == "stopped")
    window = Window.of_run(stopped)
    assert len(targets) > 9 * cfg.control.rate_hz * 0.25 and np.diff(t).max() < HELD_S  # the loop ran, never held
    assert legs.min() >= cfg.limits.stroke_min_mm and legs.max() <= cfg.limits.stroke_max_mm
    # the tilt estimated by FK from the measured lengths traces the paper's circle (clamped) at 1 rad/s
    kin = Kinematics(cfg.geometry)
    latest, last_state, est = {}, {}, []
    for ts, m in frames:
        if isinstance(m, Feedback):
            latest[m.node] = m.length_mm
            last_state[m.node] = m.state
            if len(latest) == 3 and ts > t[0] + 4.0 and ts < t[-1] - 1.0 and m.node == 3:
                pose = kin.forward((latest[1], latest[2], latest[3])).pose
                est.append((ts, pose.alpha_rad, pose.beta_rad))
    est = np.array(est)
    assert len(est) > (500 if window.on_time else 200)  # feedback at 100 Hz from each actuator, 5 s of it judged
    rho_deg = np.degrees(np.hypot(est[:, 1], est[:, 2]))
    with capsys.disabled():
        print(f"\n{report}; tilt magnitude percentiles 0/1/50/99/100: {np.percentile(rho_deg, [0, 1, 50, 99, 100]).round(2)}")
    # clamped to 14.7-20.1° (stroke less its 2 mm margin, tilt cone); the actuators overshoot the corners by ~1.3°.
    # In-process on a quiet host the tilt stays within 14.67-21.24°; in the guest, whose one CPU runs the
    # simulator, the driver and candump, late ticks cut the reach's inner corners by up to ~1.5° (13.2° seen).
    in_band = np.mean((rho_deg > 13.0) & (rho_deg < 22.0))
    if not window.on_time:
        starved(f"the tilt within 13-22° for 97 % of the time (judged for 80 %: {100 * in_band:.1f} %)", window)
    assert in_band > (0.97 if window.on_time else 0.8), (report, np.percentile(rho_deg, [0, 1, 5, 50, 95, 99, 100]))
    phase = np.unwrap(np.arctan2(est[:, 1], est[:, 2]))
    rate = np.polyfit(est[:, 0], phase, 1)[0]
    assert rate == pytest.approx(1.0, abs=0.05)  # rad/s, as the script flies it
    assert last_state == {1: FirmwareState.IDLE, 2: FirmwareState.IDLE, 3: FirmwareState.IDLE}  # disabled at the end
