"""Hardware-in-the-loop scenarios: separate processes on vcan, faults injected the way a person would.

`tvc sim` and `tvc run` (with a real NOTIFY_SOCKET) on vcan0, a Zenoh router process, and in this process
a pymavlink autopilot, a Zenoh subscriber and CAN listeners; faults are injected with `cansend` (SimFault
frames) and can-utils. Asserted is what holds on any host that runs this at all: each fault is found (its
event in the driver's log, the documented state, the MAVLink failure flag) within a generous fixed wall-time
bound, the actions reach the actuators on the bus, and the service recovers where the fault matrix says so.
Every wait returns when its event comes. How fast each fault is found is the virtual-time suite's
(tests/unit/control/test_fault_latency.py; docs/faults.md).
"""

import itertools
import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from tests.support.processes import tvc_argv
from tvc.config import load_config
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler
from tvc.protocol.codec import GROUP_NODE, Codec, CodecError, Command, Feedback, FirmwareState, Heartbeat, frame_id

pytestmark = pytest.mark.vcan
NAN = math.nan
NODES = (1, 2, 3)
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

# the wall-time bounds of "found": generous (5-10 times the virtual-time figure, and at least the fault matrix's
# bound), so that they hold on any host that runs the stack at all; the figures themselves are virtual time's
FOUND_S = {
    "silent": 5.0,  # virtual time 0.10 s, the matrix 1 s
    # 0.01-0.55 s (a burst every 0.5 s), 1.5 s: a 10 ms burst shows only in a feedback frame inside it, and a
    # starved simulator sends fewer frames (it drops its stale backlog), so the bursts it shows are fewer
    "spike": 20.0,
    "reboot": 5.0,  # 0.10 s, 1 s
    "jam": 20.0,  # 1.69 s (leg_tracking holds at 0.66 s), 10 s
    # 0.70 s, 3 s: its window (0.5 s of a leg enabled, heard and 8 mm off) starts again each time a starved
    # simulator goes silent, and beside a busy core it was not found within 10 s
    "jam_sine": 30.0,
    "stuck": 5.0,  # 0.32 s, 2.5 s
    "drift": 10.0,  # 1.07 s, 2.5 s
    "interface_down": 5.0,  # 0.11 s, 1 s
}
RESEND_S = 3.0  # the injection sent again when nothing was found by then
FLAG_AFTER_S = 10.0  # the MAVLink flag after the bound: its report read by this process, which a busy host starves
RECOVER_S = 30.0  # back to active: a jam's CLEAR_FAULT comes every 2 s; a starved guest's process start takes seconds


def port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait_until(pred, timeout_s, every_s=0.02):
    """Poll ``pred`` until it is true (returns True at once) or the timeout (False)."""
    end = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(every_s)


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
        self.states = []
        self.sub = self.session.declare_subscriber("auv/tvc/state", self._on)
        self.ap = mavlink2_connection(f"udpout:127.0.0.1:{mport}", 1, 1)
        self.mode = ("hold", 5.0, 5.0)
        self.last_setpoint_s = 0.0
        self.status, self.texts = [], []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._autopilot, daemon=True)
        self.thread.start()

    def _on(self, sample):
        item = (time.monotonic(), json.loads(sample.payload.to_bytes()))
        with self.lock:
            self.states.append(item)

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
                if kind == "circle":  # ("circle", deg, start s): 1 rad/s, from neutral, its radius grown over 2 s
                    r = math.radians(self.mode[1]) * min(1.0, (now - self.mode[2]) / 2.0)
                    pitch, yaw = r * math.cos(now), r * math.sin(now)
                elif kind == "yaw_sine":  # (kind, amplitude deg): yaw alone, 1 rad/s
                    pitch, yaw = 0.0, math.radians(self.mode[1]) * math.sin(now)
                else:
                    pitch, yaw = math.radians(self.mode[1]), math.radians(self.mode[2])
                q = list(quaternion_from_euler(0.0, pitch, yaw))
                sending_s = time.monotonic()
                for _ in range(n):
                    self.ap.mav.gimbal_device_set_attitude_send(1, 154, 0, q, NAN, NAN, NAN)
                self.last_setpoint_s = sending_s  # before the send: the driver cannot have it earlier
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

    def first_flag(self, after, bit, timeout_s):
        """Seconds from ``after`` to the first attitude status with ``bit`` in its failure flags, or None."""

        def seen():
            with self.lock:
                return next((t - after for t, flags, _, _ in self.status if t >= after and flags & bit), None)

        wait_until(lambda: seen() is not None, after + timeout_s - time.monotonic())
        return seen()

    def first_state(self, after, name, kind, timeout_s):
        """Seconds from ``after`` to the first state sample in ``name`` with a ``kind`` fault, or None (the samples
        repeat at 20 Hz: one that Zenoh drops under load is followed by the next)."""

        def seen():
            with self.lock:
                return next(
                    (
                        t - after
                        for t, s in self.states
                        if t >= after and s.get("state") == name and kind in {f["kind"] for f in s.get("faults") or ()}
                    ),
                    None,
                )

        wait_until(lambda: seen() is not None, after + timeout_s - time.monotonic())
        return seen()

    def attitude(self):
        """(pitch°, yaw°) of the newest attitude status."""
        with self.lock:
            return self.status[-1][2:] if self.status else (NAN, NAN)

    def near(self, pitch_deg, yaw_deg, tol_deg=1.0):
        return lambda: math.hypot(self.attitude()[0] - pitch_deg, self.attitude()[1] - yaw_deg) <= tol_deg

    def state(self):
        with self.lock:
            return self.states[-1][1] if self.states else {}

    def wait_state(self, name, timeout_s):
        return wait_until(lambda: self.state().get("state") == name, timeout_s, 0.05)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.ap.close()
        self.sub.undeclare()
        self.session.close()


class RunLog:
    """The driver's JSON log (its stderr): every event, lossless, stamped with its monotonic clock (``t_mono_s``,
    the same clock as this process's in one kernel). Read incrementally: a poll parses only the new lines."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._events: list[dict] = []

    def events(self, name=None):
        with self.path.open("rb") as f:
            f.seek(self._offset)
            chunk = f.read()
        end = chunk.rfind(b"\n") + 1  # whole lines only: the driver may be writing the last
        self._offset += end
        for line in chunk[:end].decode(errors="replace").splitlines():
            try:
                self._events.append(json.loads(line))
            except ValueError:
                continue
        return [e for e in self._events if name is None or e.get("event") == name]

    def first(self, after, pred, timeout_s):
        """Seconds from ``after`` to the first event that ``pred`` accepts, or None: returns when it is logged."""

        def seen():
            return next((e["t_mono_s"] - after for e in self.events() if e.get("t_mono_s", 0) >= after and pred(e)), None)

        wait_until(lambda: seen() is not None, after + timeout_s - time.monotonic(), 0.05)
        return seen()

    def tail(self, lines=30):
        return "\n".join(self.path.read_text(errors="replace").splitlines()[-lines:])


class Listener:
    """The actuators' heartbeats (and feedback) off the bus, through a kernel filter, from the moment it opens."""

    def __init__(self, channel, commands=(Command.HEARTBEAT,), ids=()):
        ids = [*ids, *(frame_id(n, c) for n in NODES for c in commands)]
        self.bus = can.Bus(interface="socketcan", channel=channel, can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in ids])
        self.codec = Codec.from_file()
        self.frames = []  # (kernel receive time, wall clock s; message)

    def until(self, pred, timeout_s):
        """Read until ``pred(frames)`` holds (True) or the timeout (False)."""
        end = time.monotonic() + timeout_s
        while not pred(self.frames):
            if time.monotonic() >= end:
                return False
            m = self.bus.recv(timeout=0.1)
            if m is not None:
                try:
                    self.frames.append((m.timestamp, self.codec.decode(m.arbitration_id, bytes(m.data))))
                except CodecError:
                    continue
        return True

    def states(self):
        return {m.node: m.state for _, m in self.frames if isinstance(m, Heartbeat)}

    def close(self):
        self.bus.shutdown()


def all_in(state):
    return lambda frames: {m.node: m.state for _, m in frames if isinstance(m, Heartbeat)} == dict.fromkeys(NODES, state)


def start_sim(h):
    h["sim"] = subprocess.Popen(tvc_argv(["sim", "--interface", "socketcan", "--channel", h["vcan"]]), stderr=h["logs"][0])


def start_run(h):
    h["run"] = subprocess.Popen(h["cmd"], stderr=h["logs"][1], env=h["env"])


def stop(p, timeout_s=20.0):
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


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
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp / "notify"), "WATCHDOG_USEC": "2000000"}
    cmd = tvc_argv(["run", "--config", str(conf), "--interface", "socketcan", "--channel", vcan])
    h = {"tmp": tmp, "vcan": vcan, "router": router, "zport": zport, "mport": mport, "cmd": cmd, "env": env}
    h.update({"notify": notify, "logs": logs, "disk": disk, "log": RunLog(tmp / "run.log")})
    start_sim(h)
    start_run(h)
    h["watch"] = watch = Watch(zport, mport)
    assert watch.wait_state("active", 60), f"the service did not become active:\n{h['log'].tail()}"
    yield h
    watch.close()
    for p in (h["run"], h["sim"], h["router"]):
        stop(p)
    h["router"].stdout.close()
    notify.close()
    for f in logs:
        f.close()
    subprocess.run(["umount", str(disk)], check=False)
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print("\n[report] fault matrix over vcan (wall time from injection, s; the figures are virtual time's):")
        for r in RESULTS:
            print("[report]   " + ", ".join(f"{k} {v}" for k, v in r.items()))


@pytest.fixture(autouse=True)
def isolated(hil, request):
    """Each case leaves the service running and active, or ends it and says so (``hil["ended"]``). One that leaves
    it latched, or a process dead, fails here; a fresh pair is then started, so that the cases after it are
    judged on their own (the failure stays reported)."""
    yield
    if hil.get("ended") == request.node.name:
        return
    dead = [name for name in ("run", "sim") if hil[name].poll() is not None]
    if not dead and hil["watch"].wait_state("active", RECOVER_S):
        return
    left = "dead: " + ", ".join(dead) if dead else hil["watch"].state().get("state")
    restart_pair(hil)
    pytest.fail(f"{request.node.name} left the service {left}; the driver's log:\n{hil['log'].tail()}")


def restart_pair(h):
    """A fresh simulator (legs at home) and driver, once every actuator heartbeats."""
    for p in (h["run"], h["sim"]):
        stop(p)
    listener = Listener(h["vcan"])
    try:
        start_sim(h)
        assert listener.until(lambda f: {m.node for _, m in f if isinstance(m, Heartbeat)} == set(NODES), 30)
    finally:
        listener.close()
    with h["watch"].lock:
        h["watch"].states.clear()
    start_run(h)
    assert h["watch"].wait_state("active", 60), h["log"].tail()


def replace_the_actuators(h):
    """A person replaces the actuators (a fresh simulator, legs at home): the driver, left running, enables them."""
    stop(h["sim"])
    with h["watch"].lock:
        h["watch"].states.clear()
    t0 = time.monotonic()
    start_sim(h)
    back = h["watch"].wait_state("active", RECOVER_S)
    return back, round(time.monotonic() - t0, 2)


def cansend(h, frame):
    subprocess.run(["cansend", h["vcan"], frame], check=True)
    return time.monotonic()


def simfault(node, mode, value=0.0):
    return f"{node << 5 | 0x1F:03X}#{mode:02X}{struct.pack('<f', value).hex().upper()}"


MODES = {"none": 0, "silent": 1, "stuck": 2, "drift": 3, "spike": 4, "jam": 5, "reboot": 9, "corrupt": 7}
COMMS, ENCODER, MOTOR = 128, 8, 32


def circle(w, radius_deg=8.0):
    """From neutral, a circle at 1 rad/s whose radius grows over 2 s: no step, whose lead (the load feedforward's
    offsets, up to 15 mm) a starved loop's stall would let the firmware run to (docs/model-in-the-loop.md, "Stalls")."""
    w.mode = ("hold", 0.0, 0.0)
    assert wait_until(w.near(0.0, 0.0), 30), w.attitude()
    w.mode = ("circle", radius_deg, time.monotonic())


def fault_case(h, name, node, mode, value, kind, state, flag, found_s, motion=("hold", 5.0, 5.0), ready=None, after=None):
    """Inject; the fault on its leg, the state and the flag, each within ``found_s`` (returning as each comes);
    the fault cleared in the simulator. Returns the result row."""
    w, log = h["watch"], h["log"]
    if motion is not None:  # None: the motion the case set up
        w.mode = motion
    ready = ready or w.near(motion[1], motion[2])
    assert wait_until(ready, 30), f"not ready for the injection: {w.state().get('state')}, attitude {w.attitude()}"
    t0 = cansend(h, simfault(node, MODES[mode], value))
    if after is not None:
        w.mode = after  # e.g. a jammed leg must be asked to move before anything shows

    def found(e):
        return e.get("event") == "fault" and e.get("kind") == kind and e.get("leg") == node - 1

    # log.first's timeout counts from t0: the latency is from the first injection
    t_fault = log.first(t0, found, min(found_s, RESEND_S))
    while t_fault is None and mode != "reboot" and time.monotonic() < t0 + found_s:
        # a simulator starved past its socket's receive buffer loses the frame: sent again (all but a reboot's
        # injection repeat harmlessly)
        cansend(h, simfault(node, MODES[mode], value))
        t_fault = log.first(t0, found, min(time.monotonic() + RESEND_S, t0 + found_s) - t0)
    if t_fault is None:
        t_fault = log.first(t0, found, found_s)
    t_state = first_state(h, t0, state, kind, found_s)
    # the flag comes in the next 10 Hz attitude report, read by this process's autopilot thread: as late as it is
    t_flag = w.first_flag(t0, flag, found_s + FLAG_AFTER_S) if flag else None
    cansend(h, simfault(node, 0))
    w.mode = ("hold", 5.0, 5.0)
    row = {"fault": name, "behaviour": state, "log_event": t_fault, "state": t_state, "mavlink_flag": t_flag, "found": found_s}
    RESULTS.append(row)
    assert t_fault is not None and t_state is not None, f"{row}\nthe driver's log:\n{log.tail(60)}"
    assert not flag or t_flag is not None, row
    return row


def first_state(h, after, name, kind, timeout_s):
    """Seconds from ``after`` until the service is in state ``name`` with a ``kind`` fault: its state event in the
    log (the faults at the change), or, where it was in that state already for another fault, a state sample."""
    w, log = h["watch"], h["log"]

    def changed(e):
        return e.get("event") == "state" and e.get("state") == name and kind in e.get("faults", ())

    def seen():
        got = [t for t in (log.first(after, changed, 0), w.first_state(after, name, kind, 0)) if t is not None]
        return min(got) if got else None

    wait_until(lambda: seen() is not None, after + timeout_s - time.monotonic(), 0.05)
    return seen()


def recovered(h, row):
    t0 = time.monotonic()
    back = h["watch"].wait_state("active", RECOVER_S)
    row["active_again_s"] = round(time.monotonic() - t0, 2) if back else None
    assert back, (row, h["log"].tail())


def only_silent(state):
    return {f["kind"] for f in state.get("faults") or ()} <= {"silent"}


def test_tracking_through_the_whole_stack(hil):
    """An 8° circle at 1 rad/s over MAVLink: the reported attitude goes round it (half a turn) while the service
    stays active with every leg inside the stroke. Its precision: tests/unit/control/test_stack_figures.py."""
    w = hil["watch"]
    circle(w)
    t0 = time.monotonic()
    turned = []

    def half_a_turn():
        p, y = w.attitude()
        if math.hypot(p, y) > 6.0:
            turned.append(math.atan2(y, p))
        return len(turned) > 2 and abs(sum(math.remainder(b - a, math.tau) for a, b in itertools.pairwise(turned))) >= math.pi

    assert wait_until(half_a_turn, 30), f"the attitude did not go round: {turned[-5:]}"
    with w.lock:
        states = [s for t, s in w.states if t >= t0]
    legs = [x for s in states for x in s.get("legs_measured_mm") or ()]
    RESULTS.append({"fault": "none: 8° circle", "half_a_turn_s": round(time.monotonic() - t0, 2), "states": len(states)})
    # active, or held while the actuators went silent (a starved guest starves the simulator past the 100 ms)
    other = [s for s in states if s["state"] != "active" and not (s["state"] == "hold" and only_silent(s))]
    assert states and not other, other[:3]
    lim = load_config().limits
    assert lim.stroke_min_mm - 0.5 <= min(legs) and max(legs) <= lim.stroke_max_mm + 0.5  # no out_of_stroke


def test_silent_actuator(hil):
    row = fault_case(hil, "actuator 2 silent", 2, "silent", 0.0, "silent", "hold", COMMS, FOUND_S["silent"])
    recovered(hil, row)


def test_sensor_spike(hil):
    # a 10 ms burst every 0.5 s, seen when a feedback frame falls into it: the next bursts show it if one does not
    row = fault_case(hil, "sensor 3 spikes 4.5 mm", 3, "spike", 4.5, "sensor_jump", "hold", ENCODER, FOUND_S["spike"])
    recovered(hil, row)


def test_node_reboots(hil):
    # back in 0.2 s: the COMMS flag may fall between two 10 Hz attitude reports, so it is not required
    row = fault_case(hil, "actuator 3 reboots", 3, "reboot", 0.0, "silent", "hold", 0, FOUND_S["reboot"])
    recovered(hil, row)


def test_actuator_jammed(hil):
    """Leg 1 jammed, then asked to move: the driver's leg_tracking holds, then the firmware's jam fault disables;
    cleared in the simulator, the next CLEAR_FAULT brings it back."""
    t0 = time.monotonic()
    row = fault_case(
        hil, "actuator 1 jammed", 1, "jam", 0.0, "actuator_fault", "disabled", MOTOR, FOUND_S["jam"], after=("hold", 0.0, 10.0)
    )
    row["leg_tracking"] = hil["log"].first(t0, lambda e: e.get("event") == "fault" and e.get("kind") == "leg_tracking", 0.0)
    recovered(hil, row)


def test_actuator_jammed_in_a_sine(hil):
    """Leg 2 jammed at neutral, then a 14° yaw sine: it moves half as far as leg 1, so its force does not saturate
    and its firmware does not fault; the driver's leg_tracking finds it and holds (docs/faults.md). Freed while
    held, it reaches its target and the service goes on."""
    w = hil["watch"]
    row = fault_case(
        hil,
        "actuator 2 jammed in a sine",
        2,
        "jam",
        0.0,
        "leg_tracking",
        "hold",
        MOTOR,
        FOUND_S["jam_sine"],
        motion=("hold", 0.0, 0.0),
        ready=w.near(0.0, 0.0),
        after=("yaw_sine", 14.0),
    )
    recovered(hil, row)


# what a refused frame taken as input would raise: a reading, a state or an error counter from a frame that was not one
LEAK_KINDS = {"sensor_jump", "sensor_stuck", "actuator_fault", "fk_failure", "bus_error", "out_of_stroke"}


def test_corrupt_and_foreign_frames_and_a_cangen_flood(hil):
    """Corrupt frames of one actuator, foreign ones and a cangen flood, while the thruster holds still: every one is
    rejected and counted, none is taken as input. Where the service and the simulator kept their schedule (no
    resync of the loop, no actuator silent), nothing at all is a fault and the legs stay within 0.5 mm; where the
    host starved the guest, what starvation does (a silent actuator held, its restart, a late estimate) is
    reported, not judged (the restart's behaviour under starvation is proven in virtual time:
    tests/unit/control/test_restart.py)."""
    w, log = hil["watch"], hil["log"]
    w.mode = ("hold", 5.0, 5.0)

    def settled():
        s = w.state()
        legs, targets = s.get("legs_measured_mm"), s.get("legs_target_mm")
        return bool(legs and targets) and w.near(5.0, 5.0, 0.3)() and max(abs(a - b) for a, b in zip(legs, targets)) < 0.3

    assert wait_until(settled, 20), w.state()
    held = w.state()
    before = held["rejected"]["can"]
    t0 = cansend(hil, simfault(2, MODES["corrupt"], 0.3))
    for frame in ("7E4#0102030405060708", "12345678#00", "024#0102", "123#DEADBEEF"):
        cansend(hil, frame)
    flood = subprocess.Popen(["cangen", hil["vcan"], "-g", "1", "-I", "7A0", "-L", "8", "-n", "1500"])  # ~1 frame/ms
    assert flood.wait(60) == 0
    cansend(hil, simfault(2, 0))

    def counted():
        a = w.state()["rejected"]["can"]
        return a.get("foreign", 0) - before.get("foreign", 0) >= 150 and a.get("bad_length", 0) > before.get("bad_length", 0)

    # of 1500 flood frames and 2 foreign ones, at least a tenth: where the guest starves the driver, the rest
    # overflow its socket's receive buffer (the kernel drops them; tests/vcan/test_vcan.py)
    ok = wait_until(counted, 20)
    after = w.state()
    faults = [e for e in log.events("fault") if e["t_mono_s"] >= t0]
    with w.lock:
        legs = [s["legs_measured_mm"] for t, s in w.states if t >= t0 and s.get("legs_measured_mm")]
    moved_mm = max(abs(a - b) for leg in legs for a, b in zip(leg, held["legs_measured_mm"]))
    loop0, loop1 = held["loop"], after["loop"]
    ticks, late = loop1["ticks"] - loop0["ticks"], loop1["late_ticks"] - loop0["late_ticks"]
    due = (after["stamp_ns"] - held["stamp_ns"]) / 1e9 * loop1["rate_hz"]
    silent = sum(e["kind"] == "silent" for e in faults)
    # the loop made 90 % of its ticks, at most 5 % of them late, and no actuator fell silent (the simulator, which
    # stands for hardware of its own, kept its schedule): the service's own figures
    kept_schedule = silent == 0 and ticks >= 0.9 * due and late <= 0.05 * ticks
    RESULTS.append(
        {
            "fault": "corrupt frames 30 %, foreign frames, cangen flood (1500 at ~1/ms)",
            "behaviour": "rejected and counted",
            "foreign_counted": after["rejected"]["can"].get("foreign", 0) - before.get("foreign", 0),
            "bad_length": after["rejected"]["can"].get("bad_length", 0) - before.get("bad_length", 0),
            "faults": sorted({e["kind"] for e in faults}),
            "legs_moved_mm": round(moved_mm, 3),
            "ticks": f"{ticks} of {due:.0f}, {late} late",
            "silent": silent,
            "judged": "all" if kept_schedule else "counts and leaks (the guest was starved)",
        }
    )
    assert ok, RESULTS[-1]
    leaks = [(e["t_mono_s"] - t0, e["kind"], e.get("leg"), e.get("detail")) for e in faults if e["kind"] in LEAK_KINDS]
    assert not leaks, (leaks, RESULTS[-1])
    if kept_schedule:
        assert len(legs) >= 20 and moved_mm < 0.5, RESULTS[-1]
        assert not faults, [(e["t_mono_s"] - t0, e["kind"], e.get("leg"), e.get("detail"), e.get("action")) for e in faults]


def test_autopilot_link_loss_flood_and_garbage(hil):
    w, log = hil["watch"], hil["log"]
    w.mode = ("hold", 6.0, -3.0)
    assert wait_until(w.near(6.0, -3.0), 30)
    w.mode = ("silence",)
    assert wait_until(lambda: time.monotonic() - w.last_setpoint_s > 0.2, 10)  # the autopilot has gone quiet
    last = w.last_setpoint_s  # the driver's timeout counts from its last setpoint
    timeout_s = load_config().control.setpoint_timeout_s

    def text_s():
        with w.lock:
            return next((t - last for t, txt in w.texts if t >= last and "no setpoint" in txt), None)

    wait_until(lambda: text_s() is not None, 10)
    t_event = log.first(last, lambda e: e.get("event") == "setpoint" and e.get("kind") == "lost", 10)
    neutral = wait_until(w.near(0.0, 0.0), 20)
    RESULTS.append(
        {"fault": "autopilot link loss", "behaviour": "neutral", "statustext": text_s(), "log_event": t_event, "neutral": neutral}
    )
    # not before the timeout after the last setpoint sent (no earlier), and then neutral
    assert text_s() is not None and text_s() >= timeout_s - 0.05, RESULTS[-1]
    assert t_event is not None and t_event >= timeout_s - 0.05 and neutral, RESULTS[-1]
    s0 = w.state()
    w.mode = ("flood", -6.0, 3.0)  # 40 setpoints per 20 ms
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    garbage = random.Random(7)  # the same datagrams every run

    def flooded():
        for _ in range(10):  # garbage on the MAVLink port too
            raw.sendto(garbage.randbytes(64), ("127.0.0.1", hil["mport"]))
        s = w.state()["rejected"]
        return s["setpoints"]["superseded"] - s0["rejected"]["setpoints"]["superseded"] > 1500 and s["mavlink"]["bad_data"] >= 30

    ok = wait_until(flooded, 30, 0.1)  # until 1500 setpoints were superseded and 30 garbage datagrams counted
    raw.close()
    w.mode = ("hold", -6.0, 3.0)  # the flood ends; the newest setpoint was the one used all along
    there = wait_until(w.near(-6.0, 3.0, 0.7), 20)
    s = w.state()["rejected"]
    RESULTS.append(
        {
            "fault": "setpoint flood and garbage datagrams",
            "behaviour": "newest used, garbage counted",
            "superseded": s["setpoints"]["superseded"] - s0["rejected"]["setpoints"]["superseded"],
            "bad_data": s["mavlink"]["bad_data"],
        }
    )
    assert ok and there, (RESULTS[-1], w.attitude())
    w.mode = ("hold", 5.0, 5.0)


def test_zenoh_router_gone_and_back_and_the_disk_full(hil):
    """The router killed for 2 s: the loop is not held by it (its group targets go on on the bus), and its state
    flows again once the router is back. The recording's small disk fills: the recording stops, the loop goes on."""
    w = hil["watch"]
    listener = Listener(hil["vcan"], (), ids=(frame_id(GROUP_NODE, Command.TARGET),))
    try:
        hil["router"].kill()
        hil["router"].wait()
        hil["router"].stdout.close()
        t_kill = time.time()
        stamps = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            m = listener.bus.recv(timeout=0.1)
            if m is not None:
                stamps.append(m.timestamp)
    finally:
        listener.close()
    hil["router"] = subprocess.Popen([sys.executable, "-c", ROUTER, str(hil["zport"])], stdout=subprocess.PIPE, text=True)
    assert hil["router"].stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    back = wait_until(lambda: bool(w.states) and w.states[-1][0] > t0, 30, 0.1)
    gaps = [b - a for a, b in zip([t_kill, *stamps], [*stamps, t_kill + 2.0])]
    RESULTS.append(
        {
            "fault": "zenoh router killed for 2 s",
            "behaviour": "service runs on",
            "group_targets": len(stamps),
            "longest_gap_s": round(max(gaps), 3),
            "state_again_s": round(time.monotonic() - t0, 2) if back else None,
        }
    )
    # a loop held by the dead router would send nothing for the 2 s; a starved guest still sends some 10 %
    assert len(stamps) >= 40 and max(gaps) < 1.5 and back, RESULTS[-1]

    def full():
        rec = (w.state().get("io") or {}).get("recorder") or {}
        return bool(rec.get("failed"))

    assert wait_until(full, 60, 0.2), w.state().get("io")  # the recording's 160 KB tmpfs fills within a minute
    rec = w.state()["io"]["recorder"]
    RESULTS.append({"fault": "recording disk full", "behaviour": "recording stops, loop goes on", "recorder": rec.get("failed")})
    assert "No space" in rec["failed"]  # and the loop goes on: the case after this one starts active (`isolated`)


def test_estop_over_zenoh_with_the_cli_then_clear(hil):
    w, log = hil["watch"], hil["log"]
    w.mode = ("hold", 6.0, 3.0)
    # the operator's tool at the driver's priority: at nice 0 the guest's CPU, busy with the simulator (-10) and the
    # driver (-5), gave its start 7 % and it took 30-45 s beside a busy host core (1.5 s on an idle one)
    nice = ["nice", "-n", "-5"] if os.geteuid() == 0 else []
    cli = [*nice, sys.executable, "-m", "tvc", "estop", "--zenoh-connect", f"tcp/127.0.0.1:{hil['zport']}", "--json"]
    listener = Listener(hil["vcan"])
    try:
        t0 = time.monotonic()
        r = subprocess.run(cli, capture_output=True, text=True, timeout=120)
        answered_s = time.monotonic() - t0
        assert r.returncode == 0 and json.loads(r.stdout)["replies"][0]["accepted"] is True, r.stderr
        t_state = log.first(t0, lambda e: e.get("event") == "state" and e.get("state") == "estop", answered_s + 10)
        t_flag = w.first_flag(t0, MOTOR, answered_s + 10)
        on_the_bus = listener.until(all_in(FirmwareState.ESTOP), 10)  # all three actuators e-stopped
        states = {n: s.name for n, s in listener.states().items()}
    finally:
        listener.close()
    latched = w.wait_state("estop", 10)
    t1 = time.monotonic()
    clears = 0
    back = False
    while not back and clears < 3:
        # a simulator starved past the driver's 0.5 s grace takes the CLEAR_FAULT late, and the driver rightly
        # latches the e-stop again (test_an_actuator_still_in_estop_after_the_grace_latches_the_estop_again): the
        # operator clears again
        r = subprocess.run([*cli, "--clear"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        clears += 1
        back = w.wait_state("active", RECOVER_S / 2)
    RESULTS.append(
        {
            "fault": "e-stop: tvc estop over Zenoh",
            "behaviour": "estop, latched",
            "cli_answered_s": round(answered_s, 2),
            "state": t_state,
            "mavlink_flag": t_flag,
            "actuators": states,
            "active_after_clear_s": round(time.monotonic() - t1, 2) if back else None,
            "clears": clears,
        }
    )
    assert t_state is not None and t_flag is not None and on_the_bus and latched and back, RESULTS[-1]


def test_the_interface_goes_down_and_comes_back(hil):
    w, log = hil["watch"], hil["log"]
    w.mode = ("hold", 6.0, 3.0)
    assert wait_until(w.near(6.0, 3.0), 30)
    found_s = FOUND_S["interface_down"]
    t0 = time.monotonic()
    subprocess.run(["ip", "link", "set", hil["vcan"], "down"], check=True)
    try:
        t_fault = log.first(t0, lambda e: e.get("event") == "fault" and e.get("kind") == "bus_error", found_s)
        t_state = first_state(hil, t0, "hold", "bus_error", found_s)
        t_flag = w.first_flag(t0, COMMS, found_s + FLAG_AFTER_S)
        holding = w.wait_state("hold", found_s)  # while it is down
    finally:
        subprocess.run(["ip", "link", "set", hil["vcan"], "up"], check=True)
    t_up = time.monotonic()
    back = w.wait_state("active", RECOVER_S)
    row = {
        "fault": f"vcan0 down ({round(t_up - t0, 2)} s), then up",
        "behaviour": "hold",
        "log_event": t_fault,
        "state": t_state,
        "mavlink_flag": t_flag,
        "found": found_s,
        "active_after_up_s": round(time.monotonic() - t_up, 2) if back else None,
    }
    RESULTS.append(row)
    assert t_fault is not None and t_state is not None and t_flag is not None and holding, (row, log.tail())
    assert back and hil["run"].poll() is None and hil["sim"].poll() is None, row  # neither process died
    assert w.state()["rejected"]["can_send_errors"] > 0
    assert wait_until(w.near(6.0, 3.0, 0.7), 20), w.attitude()  # tracking again


def test_sensor_stuck(hil):
    """Leg 1's reading frozen while the 8° circle moves it: disabled (brakes on), which stays so until someone
    looks at it (where the firmware drove the leg on the frozen reading before it was braked, its end stop, it
    never reads inside the stroke again): the actuators are replaced, and the driver, left running, enables them."""
    w = hil["watch"]
    circle(w)
    row = fault_case(
        hil,
        "sensor 1 stuck",
        1,
        "stuck",
        0.0,
        "sensor_stuck",
        "disabled",
        ENCODER,
        FOUND_S["stuck"],
        motion=None,
        ready=lambda: math.hypot(*w.attitude()) > 6.0,
    )
    row["actuators_replaced_active"] = replace_the_actuators(hil)
    assert row["actuators_replaced_active"][0], (row, hil["log"].tail())


def test_sensor_drift(hil):
    """Undetectable until the real leg, servoed on the drifting reading, reaches its end stop: braked beyond the
    stroke it stays disabled; the actuators replaced, the driver enables them."""
    row = fault_case(hil, "sensor 2 drifts 40 mm/s", 2, "drift", 40.0, "out_of_stroke", "disabled", ENCODER, FOUND_S["drift"])
    assert hil["watch"].wait_state("disabled", 10)  # latched: the leg reads outside the stroke
    row["actuators_replaced_active"] = replace_the_actuators(hil)
    assert row["actuators_replaced_active"][0], (row, hil["log"].tail())


def test_sigkill_then_restart_from_the_measured_position(hil):
    w = hil["watch"]
    w.mode = ("hold", 8.0, 0.0)
    assert wait_until(w.near(8.0, 0.0), 30)
    assert hil["run"].poll() is None, f"tvc run is not running before the kill:\n{hil['log'].tail()}"
    listener = Listener(hil["vcan"])
    try:
        killed_at = time.time()  # the kernel stamps received frames with the wall clock
        hil["run"].kill()  # SIGKILL
        hil["run"].wait()
        t0 = time.monotonic()

        def held_after_the_kill(frames):  # heartbeats stamped after it (a stall may have tripped one before)
            return {m.node for t, m in frames if isinstance(m, Heartbeat) and m.state == FirmwareState.HOLDING and t >= killed_at}

        holding = listener.until(lambda f: held_after_the_kill(f) == set(NODES), 10)
        holding_s = {}
        for stamp, m in listener.frames:
            if isinstance(m, Heartbeat) and m.state == FirmwareState.HOLDING and stamp >= killed_at:
                holding_s.setdefault(m.node, round(stamp - killed_at, 3))
    finally:
        listener.close()
    RESULTS.append(
        {"fault": "tvc run killed (SIGKILL)", "behaviour": "firmware watchdogs hold", "holding_after_s": holding_s, "bound": 5.0}
    )
    # the firmware's own 200 ms watchdog (its timing: tests/integration/test_firmware_sim.py, in virtual time)
    assert holding and sorted(holding_s) == list(NODES) and max(holding_s.values()) <= 5.0, RESULTS[-1]
    # the recordings that have begun (a driver started on the full disk leaves a file without even the magic)
    files = [f for f in sorted(hil["disk"].glob("*.mcap")) if f.read_bytes()[:5] == b"\x89MCAP"]
    r = subprocess.run([sys.executable, "-m", "tvc", "review", "--json", *map(str, files)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip(), (files, r.stderr[-3000:])
    review = json.loads(r.stdout)
    # the recorder stopped at the full disk and the writer was killed: the file was never closed, and reads back
    assert review["topics"]["/tvc/state"]["messages"] > 50 and not all(review["closed"].values()), review["closed"]
    with w.lock:
        w.states.clear()  # only what the restarted service says counts
    start_run(hil)
    assert w.wait_state("active", 120), hil["log"].tail()  # a process start in a starved guest: 30 s seen
    with w.lock:
        first = next(s for t, s in w.states if s.get("state") == "active" and s.get("legs_target_mm"))
    jump = max(abs(a - b - d) for a, b, d in zip(first["legs_target_mm"], first["legs_measured_mm"], offsets(first)))
    RESULTS.append(
        {
            "fault": "restart after SIGKILL",
            "behaviour": "starts from the measured position",
            "first_target_minus_measured_mm": round(jump, 3),
            "active_after_s": round(time.monotonic() - t0, 1),
        }
    )
    assert jump < 1.0


def offsets(state):
    """The load feedforward's offsets in a state sample's targets (forces in the firmware's units), or zeros."""
    ff = state.get("feedforward") or {}
    return ff.get("offsets_mm") or (0.0, 0.0, 0.0)


def test_sigterm_neutral_disable_exit_0(hil):
    w = hil["watch"]
    w.mode = ("hold", 8.0, 0.0)
    assert wait_until(w.near(8.0, 0.0), 30)
    tilt_before_deg = math.hypot(*w.attitude())
    notes = []
    try:
        while True:
            notes.append(hil["notify"].recv(1000).decode())
    except TimeoutError:
        pass
    t_term = time.monotonic()
    hil["run"].send_signal(signal.SIGTERM)
    assert hil["run"].wait(30) == 0, hil["log"].tail()
    stop_s = time.monotonic() - t_term
    hil["ended"] = "test_sigterm_neutral_disable_exit_0"
    listener = Listener(hil["vcan"], (Command.HEARTBEAT, Command.FEEDBACK))  # what the actuators say once it has gone
    try:
        idle = listener.until(all_in(FirmwareState.IDLE), 10)
        listener.until(lambda f: {m.node for _, m in f if isinstance(m, Feedback)} == set(NODES), 10)
        legs = {m.node: m.length_mm for _, m in listener.frames if isinstance(m, Feedback)}
    finally:
        listener.close()
    try:
        while True:
            notes.append(hil["notify"].recv(1000).decode())
    except TimeoutError:
        pass
    pose = Kinematics(load_config().geometry).forward(tuple(legs[n] for n in NODES)).pose
    tilt_deg = math.degrees(math.hypot(pose.alpha_rad, pose.beta_rad))
    RESULTS.append(
        {
            "fault": "SIGTERM",
            "behaviour": "neutral, disabled, exit 0",
            "exit_s": round(stop_s, 2),
            "tilt_after_deg": round(tilt_deg, 2),
        }
    )
    assert any("READY=1" in n for n in notes) and any("STOPPING=1" in n for n in notes)
    assert stop_s < 20.0  # its own stop_timeout_s is 3 s
    # from 8° towards neutral, then disabled (its neutral within 0.5°: test_driver_core.py, in virtual time; a
    # starved guest's loop may use up the stop's 1.8 s for the neutral move before it gets there)
    assert idle and tilt_deg < tilt_before_deg - 1.0, (RESULTS[-1], tilt_before_deg)
