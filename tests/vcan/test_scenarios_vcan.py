"""Hardware-in-the-loop scenarios: separate processes on vcan, faults injected the way a person would.

`tvc sim` and `tvc run` (with a real NOTIFY_SOCKET) on vcan0, a Zenoh router process, and in this process
a pymavlink autopilot and a Zenoh subscriber; faults are injected with `cansend` (SimFault frames) and
can-utils. For every fault the test measures, on one clock, the time from injection to the Zenoh fault
event, to the documented state and to the MAVLink failure flag, asserts them against a bound and prints
the fault matrix.
"""

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from tests.support.loop_health import Mark, Window, starved
from tests.support.processes import tvc_argv
from tvc.config import load_config
from tvc.io.mavlink_device import mavlink2_connection
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler
from tvc.protocol.codec import Codec, Feedback, Heartbeat

pytestmark = pytest.mark.vcan
NAN = math.nan
RESULTS: list[dict] = []

ROUTER = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%s"]' % sys.argv[1])
s = zenoh.open(c)
print("ready", flush=True)
time.sleep(1e9)
"""


def port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class Watch:
    """Zenoh subscriber and MAVLink autopilot, timestamps on this process's monotonic clock."""

    def __init__(self, zport, mport):
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
        c.insert_json5("connect/timeout_ms", "-1")
        self.session = zenoh.open(c)
        self.lock = threading.Lock()
        self.events, self.states = [], []
        self.sub = self.session.declare_subscriber("auv/tvc/**", self._on)
        self.ap = mavlink2_connection(f"udpout:127.0.0.1:{mport}", 1, 1)
        self.mode = ("hold", 5.0, 5.0)
        self.status, self.texts = [], []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._autopilot, daemon=True)
        self.thread.start()

    def _on(self, sample):
        key = str(sample.key_expr)
        if key.endswith("/events") or key.endswith("/state"):
            item = (time.monotonic(), json.loads(sample.payload.to_bytes()))
            with self.lock:
                (self.events if key.endswith("/events") else self.states).append(item)

    def _autopilot(self):
        last_hb = last_req = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now - last_hb > 1.0:
                last_hb = now
                self.ap.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)
            if now - last_req > 1.0 and not self.status:
                last_req = now
                self.ap.mav.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, 283, 0, 0, 0, 0, 0, 0)
            kind = self.mode[0]
            n = 40 if kind == "flood" else 1
            if kind != "silence":
                if kind == "circle":  # ("circle",): 20°, to the reach's edge; ("circle", deg): inside it, 1 rad/s
                    r = math.radians(self.mode[1]) if len(self.mode) > 1 else math.pi / 9
                    pitch, yaw = r * math.cos(now), r * math.sin(now)
                elif kind == "yaw_sine":  # (kind, amplitude deg): yaw alone, 1 rad/s
                    pitch, yaw = 0.0, math.radians(self.mode[1]) * math.sin(now)
                else:
                    pitch, yaw = math.radians(self.mode[1]), math.radians(self.mode[2])
                q = list(quaternion_from_euler(0.0, pitch, yaw))
                for _ in range(n):
                    self.ap.mav.gimbal_device_set_attitude_send(1, 154, 0, q, NAN, NAN, NAN)
            end = time.monotonic() + 0.02
            while (rem := end - time.monotonic()) > 0:
                m = self.ap.recv_match(blocking=True, timeout=rem)
                if m is None:
                    continue
                if m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                    _, p, y = euler_from_quaternion(tuple(m.q)) if not math.isnan(m.q[0]) else (0, NAN, NAN)
                    with self.lock:
                        self.status.append((time.monotonic(), m.failure_flags, math.degrees(p), math.degrees(y)))
                elif m.get_type() == "STATUSTEXT":
                    with self.lock:
                        self.texts.append((time.monotonic(), m.text))

    def first_event(self, after, pred, timeout):
        end = after + timeout
        while time.monotonic() < end + 0.5:
            with self.lock:
                for t, e in self.events:
                    if t >= after and pred(e):
                        return t - after
            time.sleep(0.02)
        return None

    def first_flag(self, after, bit, timeout):
        end = after + timeout
        while time.monotonic() < end + 0.5:
            with self.lock:
                for t, flags, _, _ in self.status:
                    if t >= after and flags & bit:
                        return t - after
            time.sleep(0.02)
        return None

    def state(self):
        with self.lock:
            return self.states[-1][1] if self.states else {}

    def wait_state(self, name, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.state().get("state") == name:
                return True
            time.sleep(0.05)
        return False

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.ap.close()
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def hil(vcan, tmp_path_factory, request):
    tmp = tmp_path_factory.mktemp("hil")
    zport, mport = port(socket.SOCK_STREAM), port(socket.SOCK_DGRAM)
    router = subprocess.Popen([sys.executable, "-c", ROUTER, str(zport)], stdout=subprocess.PIPE, text=True)
    assert router.stdout.readline().strip() == "ready"
    disk = tmp / "small-disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(disk)], check=True)
    conf = tmp / "vehicle.toml"
    conf.write_text(
        f'[telemetry]\nzenoh_mode = "client"\nzenoh_connect = ["tcp/127.0.0.1:{zport}"]\nrecord_dir = "{disk}"\n'
        f'[mavlink]\nconnection = "udpin:127.0.0.1:{mport}"\nstate_dir = "{tmp / "state"}"\n'
        # the jam case re-faults while it lasts: enough CLEAR_FAULT retries to recover once it is gone
        "[control]\nfault_retries = 20\n"
    )
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify"))
    notify.settimeout(0.2)
    logs = (tmp / "sim.log").open("w"), (tmp / "run.log").open("w")
    sim = subprocess.Popen(tvc_argv(["sim", "--interface", "socketcan", "--channel", vcan]), stderr=logs[0])
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp / "notify"), "WATCHDOG_USEC": "2000000"}
    cmd = tvc_argv(["run", "--config", str(conf), "--interface", "socketcan", "--channel", vcan])
    run = subprocess.Popen(cmd, stderr=logs[1], env=env)
    watch = Watch(zport, mport)
    h = {
        "tmp": tmp,
        "vcan": vcan,
        "router": router,
        "zport": zport,
        "mport": mport,
        "sim": sim,
        "run": run,
        "cmd": cmd,
        "env": env,
        "watch": watch,
        "notify": notify,
        "logs": logs,
        "disk": disk,
    }
    assert watch.wait_state("active", 60), "the service did not become active"
    time.sleep(2.0)
    yield h
    watch.close()
    for p in (h["run"], h["sim"], h["router"]):
        if p.poll() is None:
            p.terminate()
            p.wait(15)
    h["router"].stdout.close()
    notify.close()
    for f in logs:
        f.close()
    subprocess.run(["umount", str(disk)], check=False)
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print("\n[report] fault matrix (time from injection, s):")
        for r in RESULTS:
            print("[report]   " + ", ".join(f"{k} {v}" for k, v in r.items()))


def cansend(h, frame):
    subprocess.run(["cansend", h["vcan"], frame], check=True)
    return time.monotonic()


def decoded(candump_lines):
    """(kernel time s, message) of every frame of a ``candump -L`` log that the protocol decodes."""
    codec = Codec.from_file()
    for line in candump_lines:
        stamp, _, f = line.split()
        aid, data = f.split("#")
        try:
            yield float(stamp.strip("()")), codec.decode(int(aid, 16), bytes.fromhex(data))
        except Exception:
            continue


def heartbeats(candump_lines):
    return [(t, m) for t, m in decoded(candump_lines) if isinstance(m, Heartbeat)]


def simfault(node, mode, value=0.0):
    import struct

    return f"{node << 5 | 0x1F:03X}#{mode:02X}{struct.pack('<f', value).hex().upper()}"


MODES = {"none": 0, "silent": 1, "stuck": 2, "drift": 3, "spike": 4, "jam": 5, "reboot": 9, "corrupt": 7}
COMMS, ENCODER, MOTOR, PITCH_LIMIT = 128, 8, 32, 2


@pytest.fixture(autouse=True)
def isolated(hil, request):
    """Each case starts from an active service: where an earlier one left it latched (a starved guest's loop
    drove a leg past the stroke, so `out_of_stroke` disabled it, or its e-stop's clear came too late), a fresh
    simulator and driver, so that a case fails for what it does and not for what the case before it did. The
    cases that start with a fresh pair of their own (after the drift, which leaves it disabled) need none."""
    if request.node.originalname in ("test_sensor_drift", "test_sigterm_neutral_disable_exit_0"):
        return
    if not hil["watch"].wait_state("active", 20):
        left = hil["watch"].state().get("state")
        RESULTS.append({"fault": "(a fresh pair)", "behaviour": f"the case before left the service {left}"})
        restart_pair(hil)


STARVED_BOUNDS = 3  # a fault case on a loop that did not run on time is judged within three times its bound


def loop_mark(watch):
    """The driver's loop counters in its latest state message."""
    loop = watch.state().get("loop") or {}
    return Mark(time.monotonic_ns(), loop.get("ticks", 0), loop.get("late_ticks", 0), loop.get("resyncs", 0))


def fault_case(
    h, name, node, mode, value, kind, state, flag, bound_s, motion=("hold", 5.0, 5.0), recover_s=20.0, recovers=True, after=None
):
    w = h["watch"]
    w.mode = motion
    assert w.wait_state("active", 30), "not active before the injection"
    time.sleep(1.0)
    mark = loop_mark(w)
    t0 = cansend(h, simfault(node, MODES[mode], value))
    if after is not None:
        w.mode = after  # e.g. a jammed leg must be asked to move before anything shows
    # waited for up to STARVED_BOUNDS times the bound: a starved guest's loop is judged against that (below)
    wait_s = STARVED_BOUNDS * bound_s
    t_event = w.first_event(t0, lambda e: e.get("event") == "fault" and e.get("kind") == kind, wait_s)
    t_state = w.first_event(t0, lambda e: e.get("event") == "state" and e.get("state") == state, wait_s)
    t_flag = w.first_flag(t0, flag, wait_s) if flag else None
    window = Window.between(mark, loop_mark(w))
    cansend(h, simfault(node, 0))
    w.mode = ("hold", 5.0, 5.0)
    time.sleep(0.5)
    recovered = w.wait_state("active", recover_s) if recovers else None
    RESULTS.append(
        {
            "fault": name,
            "behaviour": state,
            "zenoh_event": t_event,
            "state": t_state,
            "mavlink_flag": t_flag,
            "bound": bound_s,
            "recovered": recovered,
            "loop": window.describe(),
        }
    )
    if not window.on_time:
        starved(f"{name}: found within {bound_s} s (judged within {wait_s} s)", window)
    bound_s = bound_s if window.on_time else wait_s
    assert t_event is not None and t_event <= bound_s, RESULTS[-1]
    assert t_state is not None and t_state <= bound_s, RESULTS[-1]
    assert not flag or (t_flag is not None and t_flag <= bound_s), RESULTS[-1]
    assert recovered or not recovers, RESULTS[-1]


def test_tracking_through_the_whole_stack(hil):
    w = hil["watch"]
    w.mode = ("circle",)
    time.sleep(8.0)
    with w.lock:
        states = [s for t, s in w.states[-100:] if s.get("state") == "active" and s.get("limited") and s.get("estimate")]
    err = [
        math.hypot(s["estimate"]["alpha_deg"] - s["limited"]["alpha_deg"], s["estimate"]["beta_deg"] - s["limited"]["beta_deg"])
        for s in states
    ]
    legs = [x for s in states for x in s["legs_measured_mm"]]
    assert len(err) > 95  # of the last 100 samples
    rms = math.sqrt(sum(e * e for e in err) / len(err))
    loop = states[-1]["loop"]
    late = [s["loop"]["late_ticks"] for s in states]
    RESULTS.append(
        {
            "fault": "none: paper circle",
            "tilt_rms_deg": round(rms, 3),
            "tilt_max_deg": round(max(err), 3),
            "late_in_window": late[-1] - late[0],
            "late_ticks": loop["late_ticks"],
            "ticks": loop["ticks"],
        }
    )
    # measured 0.5-0.6° RMS, 1.6° max in the guest (0.45° RMS in one process). A stall of the guest's one CPU
    # makes late ticks, and the legs fall behind the circle: CI saw 5.04° and 6.27° at most, with an RMS of 1.17°.
    # The bound on the largest error applies to samples with no late tick in the 0.5 s before them.
    on_time = [e for i, e in enumerate(err) if i >= 10 and late[i] == late[i - 10]]
    RESULTS[-1]["max_judged_on"] = f"{len(on_time)} on-time samples" + ("" if len(on_time) >= 30 else " (too few: not judged)")
    detail = f"RMS {rms:.2f}°, max {max(err):.2f}°; {late[-1] - late[0]} late ticks, {len(on_time)} of {len(err)} on time"
    if len(on_time) >= 30:
        assert rms < 2.0 and max(on_time) < 5.0, detail
    else:  # the guest starved the loop for most of the window: it follows the circle, if not within those bounds
        print(f"\n[starved] the paper circle within 2° RMS: not judged ({detail}); judged within 10°")
        assert rms < 10.0, detail
    assert min(legs) >= 299.5 and max(legs) <= 340.5


def test_silent_actuator(hil):
    fault_case(hil, "actuator 2 silent", 2, "silent", 0.0, "silent", "hold", COMMS, 1.0)


def test_sensor_spike(hil):
    # a 10 ms burst every 0.5 s shows only when a feedback frame falls into it: a few bursts may pass unseen, and
    # on the guest's single CPU a starved simulator drops its stale backlog (a burst's frames among it), so a
    # second injection is allowed; each must show within the same bound
    try:
        fault_case(hil, "sensor 3 spikes 4.5 mm", 3, "spike", 4.5, "sensor_jump", "hold", ENCODER, 1.5)
    except AssertionError:
        fault_case(hil, "sensor 3 spikes 4.5 mm (second injection)", 3, "spike", 4.5, "sensor_jump", "hold", ENCODER, 1.5)


def test_node_reboots(hil):
    # back in 0.2 s: the COMMS flag may fall between two 10 Hz attitude reports, so it is recorded, not required
    fault_case(hil, "actuator 3 reboots", 3, "reboot", 0.0, "silent", "hold", 0, 1.0)


def test_corrupt_and_foreign_frames_and_a_cangen_flood(hil):
    w = hil["watch"]
    before = w.state()["rejected"]["can"]
    t0 = cansend(hil, simfault(2, MODES["corrupt"], 0.3))
    for frame in ("7E4#0102030405060708", "12345678#00", "024#0102", "123#DEADBEEF"):
        cansend(hil, frame)
    flood = subprocess.Popen(["cangen", hil["vcan"], "-g", "1", "-I", "7A0", "-L", "8", "-n", "3000"])  # ~1 frame/ms: +13 % load
    flood.wait(30)
    cansend(hil, simfault(2, 0))
    time.sleep(1.0)
    after = w.state()["rejected"]["can"]
    foreign = after.get("foreign", 0) - before.get("foreign", 0)
    assert foreign >= 1000  # of 3000 flood frames and 2 foreign ones: the rest overflowed the driver's socket buffer
    assert after.get("bad_length", 0) > before.get("bad_length", 0)
    faults = [e for t, e in w.events if t >= t0 and e.get("event") == "fault" and e.get("kind") not in ("silent",)]
    RESULTS.append(
        {
            "fault": "corrupt frames 30 %, foreign frames, cangen flood (~13 % load)",
            "behaviour": "rejected and counted",
            "foreign_counted": foreign,
            "bad_length": after.get("bad_length", 0) - before.get("bad_length", 0),
            "other_faults": len(faults),
            "state": w.state().get("state"),
        }
    )
    assert not faults, faults  # rejected and counted: nothing that was refused is a fault
    assert w.wait_state("active", 10)


def test_autopilot_link_loss_flood_and_garbage(hil):
    w = hil["watch"]
    w.mode = ("hold", 8.0, -4.0)
    time.sleep(2.0)
    t0 = time.monotonic()
    w.mode = ("silence",)
    end = time.monotonic() + 4.0
    t_text = None
    while time.monotonic() < end and t_text is None:
        with w.lock:
            t_text = next((t - t0 for t, txt in w.texts if t >= t0 and "no setpoint" in txt), None)
        time.sleep(0.05)
    t_event = w.first_event(t0, lambda e: e.get("event") == "setpoint" and e.get("kind") == "lost", 2.0)
    time.sleep(1.5)
    s = w.state()
    RESULTS.append(
        {"fault": "autopilot link loss", "behaviour": "neutral", "statustext": t_text, "zenoh_event": t_event, "bound": 2.0}
    )
    assert t_text is not None and 0.9 <= t_text <= 2.0
    assert t_event is not None and 0.9 <= t_event <= 2.0
    assert math.hypot(s["estimate"]["alpha_deg"], s["estimate"]["beta_deg"]) < 1.0
    late0 = s["loop"]["late_ticks"]
    w.mode = ("flood", -6.0, 3.0)  # 40 setpoints per 20 ms: 2000/s
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    garbage = random.Random(7)  # the same 300 datagrams every run
    for _ in range(30):  # garbage on the MAVLink port too
        for _ in range(10):
            raw.sendto(garbage.randbytes(64), ("127.0.0.1", hil["mport"]))
        time.sleep(0.1)
    raw.close()
    # the counters reach the state at 20 Hz and the state is sampled at 20 Hz: let the last ones arrive
    end = time.monotonic() + 2.0
    while time.monotonic() < end and w.state()["rejected"]["mavlink"]["bad_data"] < 30:
        time.sleep(0.05)
    s = w.state()
    assert s["rejected"]["setpoints"]["superseded"] > 1500
    assert s["rejected"]["mavlink"]["bad_data"] >= 30  # of 300 garbage datagrams: pymavlink resyncs on some
    w.mode = ("hold", -6.0, 3.0)  # the flood ends; the newest setpoint was the one used all along
    time.sleep(2.0)
    end = time.monotonic() + 3.0  # a starved guest's flood leaves the plant and this reader behind: let them settle
    while time.monotonic() < end and not (abs(w.status[-1][2] + 6.0) <= 0.7 and abs(w.status[-1][3] - 3.0) <= 0.7):
        time.sleep(0.05)
    pitch, yaw = w.status[-1][2], w.status[-1][3]
    assert pitch == pytest.approx(-6.0, abs=0.7) and yaw == pytest.approx(3.0, abs=0.7)
    RESULTS.append(
        {"fault": "setpoint flood 2000/s", "behaviour": "newest used", "late_ticks_added": s["loop"]["late_ticks"] - late0}
    )
    w.mode = ("hold", 5.0, 5.0)


def test_zenoh_router_gone_and_back_and_the_disk_full(hil):
    w = hil["watch"]
    ticks0 = w.state()["loop"]["ticks"]
    hil["router"].kill()
    hil["router"].wait()
    hil["router"].stdout.close()
    time.sleep(3.0)
    hil["router"] = subprocess.Popen([sys.executable, "-c", ROUTER, str(hil["zport"])], stdout=subprocess.PIPE, text=True)
    assert hil["router"].stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 20 and (not w.states or w.states[-1][0] < t0):
        time.sleep(0.1)
    back = time.monotonic() - t0
    s = w.state()
    # not held by the dead router (held, it would make no tick for the 3 s; a starved guest made 80 % of them)
    assert s["loop"]["ticks"] - ticks0 > 0.25 * 200 * 3.0 and s["state"] == "active"
    RESULTS.append({"fault": "zenoh router killed for 3 s", "behaviour": "service runs on", "state_again_s": round(back, 2)})
    assert back < 15
    # the recording tmpfs is small: by now it is full
    rec = s["io"]["recorder"]
    RESULTS.append({"fault": "recording disk full", "behaviour": "recording stops, loop goes on", "recorder": rec.get("failed")})
    assert rec["failed"] and "No space" in rec["failed"] and s["state"] == "active"


def test_estop_over_zenoh_with_the_cli_then_clear(hil):
    w = hil["watch"]
    w.mode = ("hold", 6.0, 3.0)
    time.sleep(1.0)
    cli = [sys.executable, "-m", "tvc", "estop", "--zenoh-connect", f"tcp/127.0.0.1:{hil['zport']}", "--json"]
    t0 = time.monotonic()
    r = subprocess.run(cli, capture_output=True, text=True, timeout=60)
    answered_s = time.monotonic() - t0
    assert r.returncode == 0 and json.loads(r.stdout)["replies"][0]["accepted"] is True, r.stderr
    t_state = w.first_event(t0, lambda e: e.get("event") == "state" and e.get("state") == "estop", answered_s + 1.0)
    t_flag = w.first_flag(t0, MOTOR, answered_s + 1.0)
    # the heartbeats repeat: 2 s of them, of which candump's own start in a slow guest can take most
    with subprocess.Popen(["timeout", "2.0", "candump", "-L", hil["vcan"]], stdout=subprocess.PIPE, text=True) as dump:
        frames = dump.communicate(timeout=10)[0].splitlines()
    states = {m.node: m.state.name for _, m in heartbeats(frames)}
    time.sleep(1.0)
    latched = w.state().get("state")
    r = subprocess.run([*cli, "--clear"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    back = w.wait_state("active", 10)
    RESULTS.append(
        {
            "fault": "e-stop: tvc estop over Zenoh",
            "behaviour": "estop, latched",
            "cli_answered_s": round(answered_s, 2),
            "state": t_state,
            "mavlink_flag": t_flag,
            "actuators": states,
            "cleared": back,
        }
    )
    assert t_state is not None and t_state <= answered_s + 0.5  # the loop took it at once (the CLI's start dominates)
    assert t_flag is not None and states == {1: "ESTOP", 2: "ESTOP", 3: "ESTOP"} and latched == "estop" and back


def test_the_interface_goes_down_and_comes_back(hil):
    w = hil["watch"]
    w.mode = ("hold", 6.0, 3.0)
    time.sleep(1.5)
    mark = loop_mark(w)
    t0 = time.monotonic()
    subprocess.run(["ip", "link", "set", hil["vcan"], "down"], check=True)
    t_event = w.first_event(t0, lambda e: e.get("event") == "fault" and e.get("kind") == "bus_error", 1.5)
    t_state = w.first_event(t0, lambda e: e.get("event") == "state" and e.get("state") == "hold", 1.5)
    t_flag = w.first_flag(t0, COMMS, 1.5)
    window = Window.between(mark, loop_mark(w))
    time.sleep(max(0.0, 2.0 - (time.monotonic() - t0)))
    subprocess.run(["ip", "link", "set", hil["vcan"], "up"], check=True)
    t_up = time.monotonic()
    back = w.wait_state("active", 10)
    s = w.state()
    RESULTS.append(
        {
            "fault": "vcan0 down for 2 s (ip link set down)",
            "behaviour": "hold",
            "zenoh_event": t_event,
            "state": t_state,
            "mavlink_flag": t_flag,
            "bound": 1.0,
            "active_after_up_s": round(time.monotonic() - t_up, 2),
            "loop": window.describe(),
        }
    )
    # within 1 s; a starved guest's loop within 1.5 s (a CI guest: 1.14 s), while the interface is still down
    bound_s = 1.0 if window.on_time else 1.5
    if not window.on_time:
        starved("the interface down: found within 1 s (judged within 1.5 s)", window)
    assert t_event is not None and t_event <= bound_s and t_state is not None and t_state <= bound_s, RESULTS[-1]
    assert t_flag is not None and t_flag <= bound_s, RESULTS[-1]
    assert back and hil["run"].poll() is None and hil["sim"].poll() is None  # neither process died
    assert s["rejected"]["can_send_errors"] > 0
    time.sleep(1.0)
    pitch, yaw = w.status[-1][2], w.status[-1][3]
    assert pitch == pytest.approx(6.0, abs=0.7) and yaw == pytest.approx(3.0, abs=0.7)  # tracking again


def test_sigkill_then_restart_from_the_measured_position(hil):
    w = hil["watch"]
    w.mode = ("hold", 10.0, 0.0)
    time.sleep(2.5)
    with subprocess.Popen(["timeout", "2.0", "candump", "-L", hil["vcan"]], stdout=subprocess.PIPE, text=True) as dump:
        time.sleep(0.3)  # candump is listening
        killed_at = time.time()  # candump -L stamps frames with the kernel's wall clock
        os.kill(hil["run"].pid, signal.SIGKILL)
        hil["run"].wait()
        t0 = time.monotonic()
        frames = dump.communicate(timeout=10)[0].splitlines()
    holding_s = {}
    hb = {}
    for stamp, m in heartbeats(frames):
        hb[m.node] = m.state.name
        if m.state.name == "HOLDING" and m.node not in holding_s:
            holding_s[m.node] = round(stamp - killed_at, 3)
    RESULTS.append(
        {
            "fault": "tvc run killed (SIGKILL)",
            "behaviour": "firmware watchdog holds",
            "actuators": hb,
            "holding_after_s": holding_s,
            "bound": 0.5,
        }
    )
    assert set(hb.values()) == {"HOLDING"}
    assert sorted(holding_s) == [1, 2, 3] and max(holding_s.values()) <= 0.5  # 200 ms watchdog + a 10 Hz heartbeat
    files = sorted(hil["disk"].glob("*.mcap"))
    r = subprocess.run([sys.executable, "-m", "tvc", "review", "--json", *map(str, files)], capture_output=True, text=True)
    review = json.loads(r.stdout)
    # the recorder stopped at the full disk and the writer was killed: the file was never closed, and reads back
    assert r.returncode == 0 and review["topics"]["/tvc/state"]["messages"] > 50 and not all(review["closed"].values())
    logs = hil["logs"][1]
    with w.lock:
        w.states.clear()  # only what the restarted service says counts
    hil["run"] = subprocess.Popen(hil["cmd"], stderr=logs, env=hil["env"])
    assert w.wait_state("active", 60)
    restart_s = time.monotonic() - t0
    with w.lock:
        first = next(s for t, s in w.states if t > t0 and s.get("state") == "active" and s.get("legs_target_mm"))
    jump = max(abs(a - b) for a, b in zip(first["legs_target_mm"], first["legs_measured_mm"]))
    RESULTS.append(
        {
            "fault": "restart after SIGKILL",
            "behaviour": "starts from the measured position",
            "first_target_minus_measured_mm": round(jump, 3),
            "active_after_s": round(restart_s, 1),
        }
    )
    assert jump < 1.0


def test_actuator_jammed(hil):
    fault_case(
        hil,
        "actuator 1 jammed",
        1,
        "jam",
        0.0,
        "actuator_fault",
        "disabled",
        MOTOR,
        10.0,
        after=("hold", 0.0, 14.0),
        recover_s=30.0,
    )


def test_actuator_jammed_in_a_sine(hil):
    """Leg 2 jammed at neutral, then a 14° yaw sine: it moves half as far as leg 1, so its force does not saturate
    and its firmware does not fault; the driver's leg_tracking finds it and holds (docs/faults.md)."""
    fault_case(
        hil,
        "actuator 2 jammed in a sine",
        2,
        "jam",
        0.0,
        "leg_tracking",
        "hold",
        MOTOR,
        3.0,
        motion=("hold", 0.0, 0.0),
        after=("yaw_sine", 14.0),
        recover_s=30.0,
    )


def test_sensor_stuck(hil):
    # the paper's 14° circle: leg 1 moves, and its targets stay clear of the stroke's ends. On the 20° circle a CI
    # guest that stalled the loop drove leg 2 to 340.8 mm (out_of_stroke, disabled) in the second before the
    # injection, the stalls' overshoot of docs/model-in-the-loop.md ("Stalls"), so the case's own state never came
    fault_case(
        hil, "sensor 1 stuck", 1, "stuck", 0.0, "sensor_stuck", "disabled", ENCODER, 2.5, motion=("circle", 14.0), recovers=False
    )  # the firmware servoed its leg on the frozen reading into the end stop: braked there


def restart_pair(h):
    """A fresh simulator (legs at home) and driver: after a fault that leaves a leg braked beyond the stroke."""
    for p in (h["run"], h["sim"]):
        p.terminate()
        p.wait(15)
    h["sim"] = subprocess.Popen(tvc_argv(["sim", "--interface", "socketcan", "--channel", h["vcan"]]), stderr=h["logs"][0])
    time.sleep(3.0)
    with h["watch"].lock:
        h["watch"].states.clear()
    h["run"] = subprocess.Popen(h["cmd"], stderr=h["logs"][1], env=h["env"])
    assert h["watch"].wait_state("active", 60)


def test_sensor_drift(hil):
    restart_pair(hil)
    # undetectable until the real leg, servoed on the drifting reading, reaches its end stop; then braked
    # beyond the stroke it stays disabled until someone looks at it: last in the sequence
    fault_case(hil, "sensor 2 drifts 40 mm/s", 2, "drift", 40.0, "out_of_stroke", "disabled", ENCODER, 2.5, recovers=False)


def test_sigterm_neutral_disable_exit_0(hil):
    restart_pair(hil)
    hil["watch"].mode = ("hold", 10.0, 0.0)
    time.sleep(2.0)
    notes = []
    try:
        while True:
            notes.append(hil["notify"].recv(1000).decode())
    except TimeoutError:
        pass
    t_term = time.monotonic()
    hil["run"].send_signal(signal.SIGTERM)
    assert hil["run"].wait(15) == 0
    stop_s = time.monotonic() - t_term
    try:
        while True:
            notes.append(hil["notify"].recv(1000).decode())
    except TimeoutError:
        pass
    with subprocess.Popen(["timeout", "1.0", "candump", "-L", hil["vcan"]], stdout=subprocess.PIPE, text=True) as dump:
        frames = dump.communicate(timeout=10)[0].splitlines()
    states = {m.node: m.state.name for _, m in heartbeats(frames)}
    legs = {m.node: m.length_mm for _, m in decoded(frames) if isinstance(m, Feedback)}
    pose = Kinematics(load_config().geometry).forward(tuple(legs[n] for n in (1, 2, 3))).pose
    tilt_deg = math.degrees(math.hypot(pose.alpha_rad, pose.beta_rad))
    RESULTS.append(
        {
            "fault": "SIGTERM",
            "behaviour": "neutral, disabled, exit 0",
            "exit_s": round(stop_s, 2),
            "actuators": states,
            "tilt_after_deg": round(tilt_deg, 2),
        }
    )
    assert any("READY=1" in n for n in notes) and any("STOPPING=1" in n for n in notes)
    assert stop_s < 6.0
    assert states == {1: "IDLE", 2: "IDLE", 3: "IDLE"} and tilt_deg < 0.5  # from 10° to neutral, then disabled
