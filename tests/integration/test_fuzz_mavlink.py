"""A seeded fuzz of the MAVLink interface over real UDP on loopback against the running service with simulated
actuators: raw random datagrams, truncated and bit-flipped frames, MAVLink 1, valid CRCs with wrong lengths,
unknown ids, every dialect message with random fields, well-formed messages with NaN/inf/huge values, floods.

Asserted throughout and after: no handler raised (the device counts it: ``internal_errors``), the heartbeat
(1 Hz) and the status (10 Hz) kept coming (worst gaps at a listening autopilot < 3 s and < 1 s, ArduPilot's health
rule, on any host), the commanded tilt never beyond the limit (the reported one within the limit's 5°: how close
it keeps to it is the virtual-time tests'), the parameters unchanged, memory bounded, and a normal setpoint tracked
afterwards. ``TVC_FUZZ_SEED`` replays another seed.
"""

import itertools
import math
import os
import random
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_ardupilot_driver import EARTH_FRAME
from tests.integration.test_mavlink import Autopilot, Device, attitude, discover, of
from tests.integration.test_mavlink_transport import rss_kb, wait_for
from tests.support.loop_health import Mark, assert_never_held
from tvc.mechanism.kinematics import tilt_angle_rad
from tvc.mechanism.spatial import quaternion_from_euler

SEED = int(os.environ.get("TVC_FUZZ_SEED", "20261215"))
NAN, INF = math.nan, math.inf
HOSTILE_FLOATS = (NAN, INF, -INF, 3.0e38, -3.0e38, 1.0e-40, -0.0, 1.0e30)
EXCLUDED_COMMANDS = (
    mav.MAV_CMD_DO_FLIGHTTERMINATION,  # a random param1 e-stops or clears: the values test below covers it
    mav.MAV_CMD_REQUEST_MESSAGE,  # param1 NaN/inf: a known defect (below)
)
CLIENTS = 4  # sockets the fuzz comes from (each a peer once it sent a valid message)
IN_FLIGHT = 100  # at most this many datagrams not yet handled (the device's socket buffer holds ~200 small ones)


class Watcher(threading.Thread):
    """The autopilot: sends its heartbeat at 1 Hz and records when the device's heartbeats and statuses came."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.ap = Autopilot(port)
        self.heartbeats, self.statuses = [], []  # arrival times
        self.tilts_deg = []
        self.non_finite_statuses = 0
        self.stop = threading.Event()

    def run(self):
        next_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self.ap.heartbeat()
            m = self.ap.c.recv_match(blocking=True, timeout=0.01)
            if m is None or (m.get_srcSystem(), m.get_srcComponent()) != (1, 154):
                continue
            if m.get_type() == "HEARTBEAT":
                self.heartbeats.append(time.monotonic())
            elif m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                self.statuses.append(time.monotonic())
                if all(math.isfinite(v) for v in m.q):
                    pitch, yaw = (math.radians(v) for v in attitude(m))
                    self.tilts_deg.append(math.degrees(tilt_angle_rad(pitch, yaw)))
                else:
                    self.non_finite_statuses += 1

    def worst_gaps(self, start, end):
        def worst(times):
            ts = [start] + [t for t in times if start <= t <= end] + [end]
            return max(b - a for a, b in itertools.pairwise(ts))

        return worst(self.heartbeats), worst(self.statuses)


class Commanded(threading.Thread):
    """The driver's own side, every 10 ms: the tilt it commands (the limited setpoint) and its late ticks."""

    def __init__(self, service):
        super().__init__(daemon=True)
        self.service = service
        self.tilts_deg: list[float] = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.wait(0.01):
            st = self.service.status()
            if st is not None and st.limited is not None:
                a, b = math.radians(st.limited.alpha_deg), math.radians(st.limited.beta_deg)
                self.tilts_deg.append(math.degrees(tilt_angle_rad(a, b)))


def frame(msg_id, payload, crc_extra, seq=0, system=1, component=1, incompat=0):
    """A MAVLink 2 frame with the right CRC for ``crc_extra`` (any length: the CRC does not check it)."""
    head = bytes([len(payload) & 0xFF, incompat, 0, seq & 0xFF, system, component]) + msg_id.to_bytes(3, "little")
    crc = mav.x25crc(head + payload + bytes([crc_extra])).crc
    return b"\xfd" + head + payload + crc.to_bytes(2, "little")


class Fuzz:
    """The generators, all from one seeded ``random.Random``."""

    def __init__(self, rng):
        self.rng = rng
        self.types = sorted(mav.mavlink_map.values(), key=lambda t: t.id)
        self.mav = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.decoder = mav.MAVLink(None)

    def random_message(self, t=None):
        """A message of type ``t`` (random when None) with random field bits, addressed to the device most times."""
        rng = self.rng
        t = t or rng.choice(self.types)
        msg = self.decoder.decode(bytearray(frame(t.id, rng.randbytes(t.unpacker.size), t.crc_extra)))
        if hasattr(msg, "target_system") and rng.random() < 0.7:
            msg.target_system = rng.choice((0, 1))
            if hasattr(msg, "target_component"):
                msg.target_component = rng.choice((0, 154))
        if getattr(msg, "command", None) in EXCLUDED_COMMANDS:
            msg.command = mav.MAV_CMD_DO_SET_SERVO
        return msg

    def packed(self, msg, v1=False):
        self.mav.srcSystem = self.rng.choice((1, 1, 2, 255))
        self.mav.srcComponent = self.rng.choice((1, 190, 154, 0))
        return msg.pack(self.mav, force_mavlink1=v1)

    def hostile(self):
        """Well-formed messages the device handles, with NaN/inf/huge/denormal values."""
        rng = self.rng
        h = lambda: rng.choice(HOSTILE_FLOATS)  # noqa: E731
        kind = rng.randrange(6)
        if kind == 0:  # an angle inside ±50° (off-axis beyond is the values test's), or a q with hostile entries
            if rng.random() < 0.5:
                q = list(quaternion_from_euler(0.0, math.radians(rng.uniform(-50, 50)), math.radians(rng.uniform(-50, 50))))
            else:
                q = [rng.choice((h(), rng.uniform(-1, 1))) for _ in range(4)]
            flags = rng.choice((0, 0, 0, mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME, rng.randrange(1 << 16)))
            return self.mav.gimbal_device_set_attitude_encode(1, 154, flags, q, h(), h(), h())
        if kind == 1:  # rate mode with hostile rates
            return self.mav.gimbal_device_set_attitude_encode(1, 154, rng.choice((0, EARTH_FRAME)), [NAN] * 4, h(), h(), h())
        if kind == 2:  # hostile values for the real parameters: refused, the value in force answered
            name = rng.choice(PARAM_NAMES).encode()
            return self.mav.param_set_encode(
                1, 154, name, rng.choice((NAN, INF, -INF, 3.0e38, -3.0e38)), mav.MAV_PARAM_TYPE_REAL32
            )
        if kind == 3:
            q = [h() for _ in range(4)]
            return self.mav.autopilot_state_for_gimbal_device_encode(1, 0, 0, q, 0, h(), h(), h(), 0, h(), 0, 0, h())
        if kind == 4:
            return self.mav.param_request_read_encode(1, 154, rng.randbytes(16), rng.randrange(-32768, 32768))
        cmd = rng.choice((mav.MAV_CMD_DO_SET_SERVO, mav.MAV_CMD_DO_MOUNT_CONTROL, 0, 65535))
        if rng.random() < 0.5:
            return self.mav.command_long_encode(1, 154, cmd, 0, *(h() for _ in range(7)))
        return self.mav.command_int_encode(1, 154, 0, cmd, 0, 0, *(h() for _ in range(4)), (1 << 31) - 1, -(1 << 31), h())

    def datagram(self):
        """One datagram of a random category; (category, bytes)."""
        rng = self.rng
        kind = rng.randrange(9)
        if kind == 0:
            data = rng.randbytes(rng.randint(1, 300))
            return "raw", (rng.choice((b"\xfd", b"\xfe", b"")) + data)[:300]
        if kind == 1:
            good = self.packed(self.random_message())
            return "truncated", good[: rng.randint(1, len(good) - 1)]
        if kind == 2:
            good = bytearray(self.packed(self.random_message()))
            for _ in range(rng.randint(1, 3)):
                good[rng.randrange(len(good))] ^= 1 << rng.randrange(8)
            return "bit_flipped", bytes(good)
        if kind == 3:
            t = rng.choice([t for t in self.types if t.id < 256])
            return "mavlink1", self.packed(self.random_message(t), v1=True)
        if kind == 4:
            t = rng.choice(self.types)
            return "wrong_length", frame(t.id, rng.randbytes(rng.randint(0, 255)), t.crc_extra, incompat=rng.choice((0, 0, 1)))
        if kind == 5:
            return "unknown_id", frame(rng.randint(20_000, (1 << 24) - 1), rng.randbytes(rng.randint(0, 40)), 0)
        if kind in (6, 7):
            return "dialect", self.packed(self.random_message())
        return "hostile", self.packed(self.hostile())


PARAM_NAMES: list[str] = []


@pytest.fixture
def fuzz_device(tmp_path):
    with Device(tmp_path) as d:
        PARAM_NAMES[:] = d.service.params.names()
        yield d


def params_of(d):
    return {n: d.service.params.get(n) for n in d.service.params.names()}


def send_paced(d, socks, datagrams):
    """Send each datagram from one of ``socks``; keep at most IN_FLIGHT unhandled so none is lost."""
    dev = d.built.mavlink
    port = ("127.0.0.1", d.port)
    base = dev.counters["datagrams"]
    for i, data in enumerate(datagrams, 1):
        socks[i % len(socks)].sendto(data, port)
        if i % 50 == 0:
            wait_for(lambda i=i: dev.counters["datagrams"] - base >= i - IN_FLIGHT + 50, timeout_s=5.0)
    return dev.counters["datagrams"] - base


def test_fuzz_50000_datagrams_leave_the_device_serving_and_the_thruster_within_its_limits(fuzz_device, closing):
    d = fuzz_device
    dev = d.built.mavlink
    rng = random.Random(SEED)
    fuzz = Fuzz(rng)
    watcher = Watcher(d.port)
    closing(watcher.ap)
    discover(watcher.ap)
    watcher.start()
    commanded = Commanded(d.service)
    commanded.start()
    socks = [closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(CLIENTS)]
    for s in socks:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the device's output to the fuzz is not read
    params_before = params_of(d)
    status = d.service.status()
    assert status is not None
    tilt_max_deg = status.tilt_max_deg
    send_paced(d, socks, (fuzz.datagram()[1] for _ in range(2_000)))  # warm-up (allocator, first counters)
    rss_start_kb = rss_kb()
    t0 = time.monotonic()
    loop0 = Mark.of(d.service.stats)
    first = dev.counters["datagrams"]
    every_type = [fuzz.packed(fuzz.random_message(t)) for t in fuzz.types]  # every dialect message at least once
    send_paced(d, socks, every_type)
    categories = {"every_dialect_message": len(every_type)}
    for _ in range(16):  # 16 rounds of 3,000 paced datagrams and a flood of 200 unpaced
        batch = []
        for _ in range(3_000):
            kind, data = fuzz.datagram()
            categories[kind] = categories.get(kind, 0) + 1
            batch.append(data)
        send_paced(d, socks, batch)
        flood = [fuzz.packed(fuzz.random_message(rng.choice(fuzz.types))) for _ in range(200)]
        for data in flood:
            socks[0].sendto(data, ("127.0.0.1", d.port))
        categories["flood"] = categories.get("flood", 0) + len(flood)
    wait_for(lambda: False, timeout_s=0.3)
    t1 = time.monotonic()
    handled = dev.counters["datagrams"] - first
    sent = sum(categories.values())
    rss_growth_kb = rss_kb() - rss_start_kb
    worst_hb_s, worst_status_s = watcher.worst_gaps(t0, t1)
    watcher.stop.set()
    watcher.join(2)
    commanded.stop.set()
    commanded.join(2)
    assert_never_held(d.service.stats, loop0)
    late = d.service.stats.late_ticks
    ap = watcher.ap
    msgs = ap.settle([], lambda: ap.set_attitude(6.0, -4.0), 6.0, -4.0, 0.5)  # a normal setpoint afterwards
    pitch, yaw = attitude(of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1])
    counters = dev.snapshot_counters()
    print(
        f"seed {SEED}: {sent} datagrams in {t1 - t0:.1f} s ({categories}), {handled} handled; worst gaps: heartbeat "
        f"{worst_hb_s:.2f} s, status {worst_status_s:.2f} s; max tilt {max(watcher.tilts_deg):.2f}° (limit "
        f"{tilt_max_deg}°, commanded {max(commanded.tilts_deg):.2f}°, {late} late ticks in all); "
        f"RSS growth {rss_growth_kb} kB; counters {counters}"
    )
    assert sent >= 50_000 and handled >= 48_000  # only some of the unpaced floods may be lost
    assert counters["internal_errors"] == 0  # no handler raised
    assert worst_hb_s < 3.0 and worst_status_s < 1.0  # "Mount: not healthy" never
    # the driver never commands past the tilt limit, whatever the host; the motion passes it by little (≤ 0.3° in
    # virtual time: tests/unit/control/test_load_feedforward.py; stalls add their own overshoot, up to 2.6° on a
    # CI host that stalled the loop: docs/model-in-the-loop.md, "Stalls", tests/unit/control/test_late_ticks.py)
    assert commanded.tilts_deg and max(commanded.tilts_deg) <= tilt_max_deg + 1e-6
    assert watcher.tilts_deg and max(watcher.tilts_deg) <= tilt_max_deg + 5.0
    assert params_of(d) == params_before
    assert rss_growth_kb < 8 * 1024
    assert counters["peers"] <= CLIENTS + 1
    assert pitch == pytest.approx(6.0, abs=0.5) and yaw == pytest.approx(-4.0, abs=0.5)


def test_fuzz_hostile_command_parameter_and_attitude_values(fuzz_device, closing):
    """Hostile values where the device must decide, not just survive. Each group names the defect of issue 15 it
    found on e76c776; those are fixed on branch mavlink-values (not here), so this test passes once both are merged."""
    d = fuzz_device
    dev = d.built.mavlink
    rng = random.Random(SEED + 1)
    ap = closing(Autopilot(d.port))
    discover(ap)
    ap.settle([], lambda: ap.set_attitude(5.0, 0.0), 5.0, 0.0, 0.5)
    status = d.service.status()
    assert status is not None
    tilt_max_deg = status.tilt_max_deg

    def acks(command, param1, kind):
        if kind == "long":
            ap.c.mav.command_long_send(1, 154, command, 0, param1, 0, 0, 0, 0, 0, 0)
        else:
            ap.c.mav.command_int_send(1, 154, 0, command, 0, 0, param1, 0, 0, 0, 0, 0, 0.0)
        acked = lambda msgs: [m.result for m in of(msgs, "COMMAND_ACK") if m.command == command]  # noqa: E731
        got = ap.collect_until(acked, 10.0, every=lambda: ap.set_attitude(5.0, 0.0))
        return acked(got + ap.collect(0.02))  # one ACK, not two

    refused = (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED, mav.MAV_RESULT_FAILED)
    # issue 15 defect 6 (branch mavlink-values): REQUEST_MESSAGE with param1 NaN/inf raised and got no ACK
    for param1 in (NAN, INF, -INF):
        for kind in ("long", "int"):
            got = acks(mav.MAV_CMD_REQUEST_MESSAGE, param1, kind)
            assert len(got) == 1 and got[0] in refused, (param1, kind, got)
    # issue 15 defect 2 (branch mavlink-values): DO_FLIGHTTERMINATION e-stops only on param1 > 0.5, clears only on
    # exactly 0; 0.5, -1, 0.3, 0.49 were accepted (0.5 e-stopped, the others cleared a latched e-stop)
    for latched in (False, True):
        if latched:
            assert acks(mav.MAV_CMD_DO_FLIGHTTERMINATION, 1.0, "long") == [mav.MAV_RESULT_ACCEPTED]
        for param1 in (0.5, -1.0, 0.3, 0.49, NAN, INF, -INF):
            got = acks(mav.MAV_CMD_DO_FLIGHTTERMINATION, param1, rng.choice(("long", "int")))
            assert got == [mav.MAV_RESULT_DENIED], (param1, latched, got)
            # latched, it stays e-stopped; else it is not (a hold for silent legs, the host's, aside)
            assert (d.service.core.state.value == "estop") == latched, (param1, latched, d.service.core.state.value)
    assert acks(mav.MAV_CMD_DO_FLIGHTTERMINATION, 0.0, "long") == [mav.MAV_RESULT_ACCEPTED]
    # issue 15 defect 7 (branch mavlink-values): the documented minimum of TVC_FB_TMO (0.01) arrives as float32 and
    # was refused
    ap.c.mav.param_set_send(1, 154, b"TVC_FB_TMO", 0.01, mav.MAV_PARAM_TYPE_REAL32)
    answer = [
        m.param_value for m in of(ap.collect_until(lambda m: of(m, "PARAM_VALUE")), "PARAM_VALUE") if m.param_id == "TVC_FB_TMO"
    ]
    assert answer and answer[0] == pytest.approx(0.01, rel=1e-6)
    # issue 15 defect 6 (branch mavlink-values): SET_ATTITUDE 80° or more off the thrust axis raised (yaw 180°:
    # InputError, near-lateral: ZeroDivisionError) or diverged (pitch 45°/yaw 89°) instead of being clamped
    off_axis = [(0.0, 180.0), (45.0, 89.0), (0.0, 90.0), (89.9, 0.0), (-89.0, 30.0), (10.0, -120.0)]
    off_axis += [(rng.uniform(-90, 90), rng.choice((-1, 1)) * rng.uniform(60, 180)) for _ in range(30)]
    worst, checked = (0.0, None), 0
    for pitch, yaw in off_axis:
        msgs = ap.collect(0.1, every=lambda p=pitch, y=yaw: ap.set_attitude(p, y))
        for st in of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS"):
            p, y = (math.radians(v) for v in attitude(st))
            worst = max(worst, (math.degrees(tilt_angle_rad(p, y)), (pitch, yaw)), key=lambda w: w[0])
        limited = d.service.status().limited  # what the driver commands: at most the limit, on any host
        if limited is not None:  # None while it is not active (re-enabling after the e-stop cleared above, a hold)
            checked += 1
            a, b = math.radians(limited.alpha_deg), math.radians(limited.beta_deg)
            assert math.degrees(tilt_angle_rad(a, b)) <= tilt_max_deg + 1e-6, (pitch, yaw, limited)
    assert checked >= len(off_axis) // 2
    assert worst[0] <= tilt_max_deg + 5.0, worst  # never diverged (the defect's pitch 45°/yaw 89° case), any host
    assert dev.counters["internal_errors"] == 0
    msgs = ap.settle([], lambda: ap.set_attitude(-6.0, 5.0), -6.0, 5.0, 0.5)
    pitch, yaw = attitude(of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1])
    assert pitch == pytest.approx(-6.0, abs=0.5) and yaw == pytest.approx(5.0, abs=0.5)


FLOOD_S = 5.0


def test_a_full_speed_flood_leaves_the_status_and_the_heartbeat_on_time():
    """The fuzz above at full speed from a process of its own (tests/bench/mavlink_flood.py measures it): the
    device's output comes before its input and a cycle's input is bounded: the device sends a status at least every
    0.3 s and a heartbeat at least every 1.5 s, and ArduPilot's health rule (a status at least every second) holds at
    the listening autopilot. The listener shares this process with the service and the simulator, so with a core
    taken by other work it hears a status up to 0.31 s late (one run of three): the 0.3 s goal at the autopilot is
    the benchmark's (tests/bench/mavlink_flood.py), the device's own schedule is this test's."""
    from tests.bench.mavlink_flood import flood

    r = flood(FLOOD_S, quiet=False)
    print(f"a {r['seconds']} s flood: {r}")
    assert r["worst_status_gap_at_the_device_s"] <= 0.3
    assert r["worst_status_gap_s"] <= 1.0 and r["worst_heartbeat_gap_s"] <= 1.5
    assert r["flood_cycles"] > 0 and r["sent_per_s"] > 2 * r["datagrams_handled_per_s"]  # it was a flood ...
    assert r["internal_errors"] == 0 and r["peers"] <= CLIENTS + 1  # ... and only that
