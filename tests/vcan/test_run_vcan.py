"""`tvc run` against `tvc sim`, separate processes on vcan, recorded by candump as a person would."""

import json
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from tests.support.processes import start_tvc as start
from tests.support.processes import stop_all, wait_for_line
from tvc.config import load_config
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import Codec, CodecError, Feedback, FirmwareState, GroupTarget

pytestmark = pytest.mark.vcan
FLY_S = 6.0


def tail(path, lines=40):
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def read_candump(path, codec):
    """(timestamp, decoded) for every frame of a `candump -L` log that fits the protocol."""
    out = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 3 or "#" not in parts[2]:
            continue  # the line candump is still writing
        aid, data = parts[2].split("#")
        try:
            out.append((float(parts[0].strip("()")), codec.decode(int(aid, 16), bytes.fromhex(data))))
        except (CodecError, ValueError):
            continue
    return out


def final_states(path, codec):
    """The newest firmware state each actuator's feedback reports in a `candump -L` log."""
    return {m.node: m.state for _, m in read_candump(path, codec) if isinstance(m, Feedback)}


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
        # the actuators' command watchdog set short (control.actuator_watchdog_ms, off by default): the paper circle
        # runs along the reach's edge, and a stall of a starved guest's loop lets the firmware run to the last
        # target, which the load feedforward leads by its offsets, past the stroke (341 mm beside a busy core;
        # docs/model-in-the-loop.md, "Stalls"); with the watchdog a stalled leg holds where it is
        conf = tmp_path / "tvc.toml"
        conf.write_text("[control]\nactuator_watchdog_ms = 25\n")
        run = start(
            ["run", "--config", str(conf), "--interface", "socketcan", "--channel", vcan, "--script", "circle"],
            tmp_path / "run.log",
            env={**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")},
        )
        while not any("READY=1" in n for n in notes):
            notes.append(sock.recv(1000).decode())
        time.sleep(FLY_S)  # the script's circle: the scenario is a flight of this length
        run.send_signal(signal.SIGTERM)
        rc = run.wait(cfg.control.stop_timeout_s + 15)  # the guest's one CPU makes the teardown slow
        assert rc == 0, f"tvc run exited {rc}; the end of its log:\n{tail(tmp_path / 'run.log')}"
        sock.settimeout(0.5)
        try:
            while True:
                notes.append(sock.recv(1000).decode())
        except TimeoutError:
            pass
        end = time.monotonic() + 10.0  # candump has the actuators' feedback after the stop: all three disabled
        while time.monotonic() < end and final_states(log, codec) != dict.fromkeys((1, 2, 3), FirmwareState.IDLE):
            time.sleep(0.1)
    finally:
        stop_all(run, sim, dump)
        sock.close()
    events = [json.loads(line) for line in (tmp_path / "run.log").read_text().splitlines()]
    faults = [(e["kind"], e.get("leg"), e["detail"]) for e in events if e["event"] == "fault"]  # no leg: the whole service
    cleared = [(e["kind"], e.get("leg")) for e in events if e["event"] == "fault_cleared"]
    report = f"[report] tvc run over vcan: {len(faults)} faults {sorted({k for k, _, _ in faults})}"
    # a starved guest may starve the simulator past the feedback timeout: silent, then heard again. The load
    # monitor (on by default) may report a load on this clean flight in a starved guest: a report-only finding that
    # moves nothing (its false alarms are issue 25's, measured in virtual time by tests/bench/loads_sweep.py); it is
    # printed. Nothing else
    report_only = {"duct_fouling", "leg_friction"}
    assert all(kind == "silent" or kind in report_only for kind, _, _ in faults), faults
    assert cfg.control.fault_actions.duct_fouling.value == cfg.control.fault_actions.leg_friction.value == "report"
    stopping_s = next(e["t_mono_s"] for e in events if e["event"] == "stopping")  # SIGTERM taken
    flown = [
        (e["kind"], e.get("leg"))
        for e in events
        if e["event"] == "fault" and e["t_mono_s"] < stopping_s - 0.5 and e["kind"] not in report_only
    ]
    assert not set(flown) - set(cleared), (faults, cleared)  # each heard again while it flew
    assert any("STOPPING=1" in n for n in notes)
    frames = read_candump(log, codec)
    targets = [(ts, m.lengths_mm) for ts, m in frames if isinstance(m, GroupTarget)]
    t = np.array([ts for ts, _ in targets])
    legs = np.array([L for _, L in targets])
    assert len(targets) > 100  # the loop ran (its rate on a quiet host: 200 Hz; the guest's is the guest's)
    assert legs.min() >= cfg.limits.stroke_min_mm and legs.max() <= cfg.limits.stroke_max_mm
    # the tilt estimated by FK from the measured lengths traces the paper's circle (clamped) at 1 rad/s
    kin = Kinematics(cfg.geometry)
    latest, last_state, est = {}, {}, []
    for ts, m in frames:
        if isinstance(m, Feedback):
            latest[m.node] = m.length_mm
            last_state[m.node] = m.state
            if len(latest) == 3 and ts > t[0] + 3.0 and ts < t[-1] - 0.5 and m.node == 3:
                pose = kin.forward((latest[1], latest[2], latest[3])).pose
                est.append((ts, pose.alpha_rad, pose.beta_rad))
    est = np.array(est)
    assert len(est) > 50  # feedback at 100 Hz from each actuator, FLY_S - 3.5 s of it judged
    rho_deg = np.degrees(np.hypot(est[:, 1], est[:, 2]))
    with capsys.disabled():
        print(f"\n{report}; tilt magnitude percentiles 0/1/50/99/100: {np.percentile(rho_deg, [0, 1, 50, 99, 100]).round(2)}")
    # clamped to 14.7-20.1° (stroke less its 2 mm margin, tilt cone): the median on that band, whatever late ticks
    # cut from the corners (how closely it follows: tests/unit/control/test_stack_figures.py, in virtual time)
    assert 13.0 < np.median(rho_deg) < 22.0, (report, np.percentile(rho_deg, [0, 1, 5, 50, 95, 99, 100]))
    phase = np.unwrap(np.arctan2(est[:, 1], est[:, 2]))
    rate = np.polyfit(est[:, 0], phase, 1)[0]
    # round in the script's direction (1 rad/s): a starved guest's stalls hold the legs (watchdog trips) and then
    # let them catch up, and the rate fitted over the window came to 0.47 and 1.27 rad/s (its tracking: virtual time)
    assert 0.2 < rate < 2.0, rate
    assert last_state == {1: FirmwareState.IDLE, 2: FirmwareState.IDLE, 3: FirmwareState.IDLE}  # disabled at the end
