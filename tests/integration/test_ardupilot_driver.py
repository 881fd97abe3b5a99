"""ArduPilot's mount driver for MAVLink gimbal devices (MNT1_TYPE 6: AP_Mount_Gremsy in 4.5/4.6, AP_Mount_MAVLink on
master) played as its source describes (../shared/design/ardupilot-mount-driver.md), over real UDP on loopback
against the running service with simulated actuators.

What is played, on one link: ArduSub's HEARTBEAT (MAV_TYPE_SUBMARINE) and, just after it, the GCS heartbeat
(255/190) ArduPilot forwards; REQUEST_MESSAGE(283) at most once a second until GIMBAL_DEVICE_INFORMATION (the
ACK ignored); then the 50 Hz update: AUTOPILOT_STATE_FOR_GIMBAL_DEVICE and one GIMBAL_DEVICE_SET_ATTITUDE per
update (two for the 4.5 retract). What is judged as ArduPilot does: a status is processed only if addressed to
system 0 or to the autopilot's own (MAVLink_routing.cpp), and the mount is healthy while the last processed
status is at most 1 s old and carries none of ENCODER, POWER, MOTOR, SOFTWARE, COMMS. (The 10 s wait after
boot before the driver looks for the gimbal is not played.)
"""

import math
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_mavlink import Autopilot, Device, discover, of
from tests.support.waits import until
from tvc.io.mavlink.attitude_out import mavlink_version
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

NAN = math.nan
AUTOPILOT = (1, 1)
GIMBAL = (1, 154)
INFORMATION = mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION
EARTH_FRAME = mav.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mav.GIMBAL_DEVICE_FLAGS_PITCH_LOCK | mav.GIMBAL_DEVICE_FLAGS_YAW_LOCK
CRITICAL = (
    mav.GIMBAL_DEVICE_ERROR_FLAGS_ENCODER_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_POWER_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR
)
RC_RATE_RADS = math.radians(30.0)  # MNT1_RC_RATE = 30 °/s: ArduSub's tilt/pan buttons
UPDATE_S = 0.02  # the 50 Hz update
HEALTH_AGE_S = 1.0


def angle(pitch_deg, yaw_deg, flags=0):
    """Quaternion::from_euler (ZYX), rates NaN; flags 0 (body-frame yaw) or 28 (earth-frame yaw)."""
    return flags, list(quaternion_from_euler(0.0, math.radians(pitch_deg), math.radians(yaw_deg))), (NAN, NAN, NAN)


def rate(pitch_rads, yaw_rads, flags=0):
    return flags, [NAN] * 4, (0.0, pitch_rads, yaw_rads)


RETRACT = (mav.GIMBAL_DEVICE_FLAGS_RETRACT, [NAN] * 4, (0.0, 0.0, 0.0))


class ArduPilotMount:
    """The autopilot side of one link: the driver's sends, its router's rule and its health rule."""

    def __init__(self, port):
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", *AUTOPILOT)
        self.gcs = mav.MAVLink(self.c, srcSystem=255, srcComponent=190)  # forwarded as is, on the same link
        self.info = None
        self.requests = []  # times of the REQUEST_MESSAGE sends
        self.last_request = -math.inf
        self.next_heartbeat = -math.inf
        self.status = None  # the last processed status
        self.status_at = None
        self.delta_yaws = []  # (time, delta_yaw) of every processed status: not used by ArduPilot
        self.routed_away = 0  # statuses ArduPilot's router would have forwarded elsewhere
        self.processed = 0
        self.unhealthy = []  # (time, why) of every update at which the mount was not healthy
        self.heading_rad = 0.0
        self.send_vehicle_state = True  # AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, once informed
        self.texts = []  # (time, text) of every STATUSTEXT
        self.flags = []  # (time, failure_flags) of every processed status

    def _receive(self, until):
        while True:
            m = self.c.recv_match(blocking=True, timeout=max(0.0, until - time.monotonic()))
            if m is None:
                return
            kind = m.get_type()
            if kind == "GIMBAL_DEVICE_INFORMATION" and (m.get_srcSystem(), m.get_srcComponent()) == GIMBAL:
                if self.info is None:
                    self.info, self.info_at = m, time.monotonic()
            elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                if m.target_system not in (0, AUTOPILOT[0]):  # MAVLink_routing.cpp: forwarded, never seen locally
                    self.routed_away += 1
                elif (m.get_srcSystem(), m.get_srcComponent()) == GIMBAL:
                    self.status, self.status_at = m, time.monotonic()
                    self.processed += 1
                    self.delta_yaws.append((self.status_at, m.delta_yaw))
                    self.flags.append((self.status_at, m.failure_flags))
            elif kind == "STATUSTEXT" and (m.get_srcSystem(), m.get_srcComponent()) == GIMBAL:
                self.texts.append((time.monotonic(), m.text))

    def healthy(self, now):
        if self.info is None or self.status is None:
            return False, "not found or not informed"
        if now - self.status_at > HEALTH_AGE_S:
            return False, f"no status for {now - self.status_at:.2f} s"
        if self.status.failure_flags & CRITICAL:
            return False, f"failure_flags {self.status.failure_flags}"
        return True, ""

    def update(self, targets, check_health=True):
        """One 50 Hz update of the driver: heartbeats when due, the request loop or the target stream."""
        now = time.monotonic()
        if now >= self.next_heartbeat:
            self.next_heartbeat = now + 1.0
            self.c.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)
            self.gcs.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        if self.info is None:
            if now - self.last_request >= 1.0:
                self.last_request = now
                self.requests.append(now)
                self.c.mav.command_long_send(*GIMBAL, mav.MAV_CMD_REQUEST_MESSAGE, 0, INFORMATION, 0, 0, 0, 0, 0, 0)
            return
        if self.send_vehicle_state:
            q = list(quaternion_from_euler(0.0, 0.0, self.heading_rad))
            self.c.mav.autopilot_state_for_gimbal_device_send(
                AUTOPILOT[0], 0, int(now * 1e6) & 0xFFFFFFFFFFFFFFFF, q, 0, 0.0, 0.0, 0.0, 0, NAN, 0, 0, 0.0
            )
        for flags, q, rates in targets:
            self.c.mav.gimbal_device_set_attitude_send(*GIMBAL, flags, q, *rates)
        if check_health:
            ok, why = self.healthy(now)
            if not ok:
                self.unhealthy.append((now, why))

    def run(self, seconds, targets, check_health=True, until=None):
        """``targets``: the messages of every update (a list), or a function of the time since the start."""
        start = time.monotonic()
        next_update = start
        while (now := time.monotonic()) < start + seconds and not (until and until()):
            if now >= next_update:
                next_update += UPDATE_S
                self.update(targets(now - start) if callable(targets) else targets, check_health)
            self._receive(min(next_update, start + seconds))

    def reported(self):
        """(pitch, yaw) in degrees as ArduPilot logs them: Euler ZYX, body-frame yaw."""
        _, pitch, yaw = euler_from_quaternion(tuple(self.status.q))
        return math.degrees(pitch), math.degrees(yaw)


TOLERANCE_DEG = 1.0  # the reported attitude against its target, once it got there (exactly: tests/unit/test_ardupilot_mount.py)
ARRIVE_S = 30.0  # the time it may take to get there on a host that starves the loop: generous


def settle(mount, targets, pitch_deg, yaw_deg, what):
    """The update stream of ``targets`` until the reported attitude is within TOLERANCE_DEG of (pitch, yaw), and
    within it again in a report at least 0.3 s later (it rests there, not swinging through); fails, saying where it
    was, if that did not happen within ARRIVE_S (a starved loop may swing and come back: its precision is virtual
    time's)."""
    near = lambda: mount.status is not None and math.dist(mount.reported(), (pitch_deg, yaw_deg)) <= TOLERANCE_DEG  # noqa: E731
    mount.run(ARRIVE_S, targets, until=near)
    assert near(), (what, mount.reported(), (pitch_deg, yaw_deg))
    arrived = time.monotonic()
    mount.run(ARRIVE_S, targets, until=lambda: time.monotonic() >= arrived + 0.3 and near())
    assert near(), (what, mount.reported(), (pitch_deg, yaw_deg))


def test_ardusub_drives_the_thruster_as_its_mount_driver_does(tmp_path, closing):
    with Device(tmp_path) as d:
        mount = ArduPilotMount(d.port)
        closing(mount.c)
        t0 = time.monotonic()
        # discovery: the request loop until the information (and the first status) has come
        mount.run(30.0, [], check_health=False, until=lambda: mount.info is not None and mount.status is not None)
        assert mount.info is not None, "no GIMBAL_DEVICE_INFORMATION"
        found_after_s = mount.info_at - t0
        assert len(mount.requests) <= found_after_s + 1.0  # at most once a second
        assert all(b - a >= 0.99 for a, b in zip(mount.requests, mount.requests[1:]))
        # MNT1 limits: the information's, rounded to whole degrees toward zero
        lim = {k: int(math.degrees(getattr(mount.info, k))) for k in ("pitch_min", "pitch_max", "yaw_min", "yaw_max")}
        assert lim["pitch_max"] >= 14 and lim["yaw_max"] >= 14 and lim["pitch_min"] <= -14 and lim["yaw_min"] <= -14
        fw = mount.info.firmware_version
        assert [fw & 0xFF, fw >> 8 & 0xFF, fw >> 16 & 0xFF] == [0, 1, 0]  # tvc 0.1.0 as "fw:0.1.0.0"
        healthy_from = time.monotonic()

        # ArduSub's default: RC targeting, MNT1_RC_RATE 30 °/s; a 50 Hz stream of zeros, a button held for a while.
        # Here: it moves the way the button says while held (until 3° of travel: how far per second is the
        # virtual-time test's), and stops when released
        settle(mount, [rate(0.0, 0.0)], 0.0, 0.0, "rate 0 holds neutral")
        for axis, sign in (("pitch", 1.0), ("yaw", -1.0)):
            k = 0 if axis == "pitch" else 1
            before = mount.reported()
            held = [rate(sign * RC_RATE_RADS, 0.0) if axis == "pitch" else rate(0.0, sign * RC_RATE_RADS)]
            mount.run(ARRIVE_S, held, until=lambda b=before, k=k, s=sign: s * (mount.reported()[k] - b[k]) >= 3.0)
            moved = mount.reported()
            assert sign * (moved[k] - before[k]) >= 3.0, (axis, before, moved)  # the right way
            released = time.monotonic()
            mount.run(ARRIVE_S, [rate(0.0, 0.0)], until=lambda r=released: mount.status_at > r + 0.5)
            after = mount.reported()
            mount.run(0.5, [rate(0.0, 0.0)])
            print(f"rate mode: {axis} {moved[k] - before[k]:.2f}° when seen moving, {after[k] - before[k]:.2f}° stopped")
            assert sign * (after[k] - before[k]) < 3.0 + 10.0, (axis, before, after)  # it stopped soon after the release
            assert abs(after[1 - k] - before[1 - k]) < 1.0, (axis, before, after)  # the other axis stays
            assert math.dist(mount.reported(), after) < 0.5, (axis, mount.reported(), after)  # released: it stopped

        # MAVLink targeting: an angle, body-frame yaw (flags 0)
        settle(mount, [angle(-10.0, 8.0)], -10.0, 8.0, "angle")
        assert mount.status.flags & mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
        # earth-frame yaw (flags 28) at a heading of 32.6°: 38.6° from North is 6° right of the nose
        mount.heading_rad = math.radians(32.6)
        settle(mount, [angle(5.0, 38.6, EARTH_FRAME)], 5.0, 6.0, "earth-frame yaw")
        mount.heading_rad = math.radians(-20.0)  # the vehicle turns: the thruster keeps pointing at 38.6° from North
        settle(mount, [angle(5.0, -12.0, EARTH_FRAME)], 5.0, 8.0, "earth-frame yaw after a turn")
        # RETRACT as 4.5/4.6 send it: the retract message, then an angle-0 message with flags 0, every update
        settle(mount, [RETRACT, angle(0.0, 0.0)], 0.0, 0.0, "retract (4.5)")
        settle(mount, [angle(8.0, -6.0)], 8.0, -6.0, "angle")
        settle(mount, [RETRACT], 0.0, 0.0, "retract (master)")  # master: the retract message only
        settle(mount, [angle(-6.0, 4.0)], -6.0, 4.0, "angle")
        settle(mount, [angle(0.0, 0.0)], 0.0, 0.0, "neutral")  # NEUTRAL: MNT1_NEUTRAL_x (0, 0, 0) as an angle, flags 0
        ran_s = time.monotonic() - healthy_from

        # "Mount: not healthy" never for want of a status (one at most 1 s old, on any host); the only flag that made
        # it unhealthy may be COMMS for silent legs: the simulator in the service's process starved by the host
        comms = f"failure_flags {mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR}"
        assert [why for _, why in mount.unhealthy if why != comms] == [], mount.unhealthy[:5]
        # every status reaches the mount driver (10 Hz; at least one a second on any host: the health rule's)
        assert mount.routed_away == 0 and mount.processed >= ran_s, (mount.processed, ran_s)
        rejected = dict(d.counters().setpoints.rejected)
        assert rejected == {}, rejected
        assert (d.counters().mavlink or {})["internal_errors"] == 0
        # delta_yaw: the vehicle's heading (-20° at the end) once AUTOPILOT_STATE_FOR_GIMBAL_DEVICE streams
        assert mount.status.delta_yaw == pytest.approx(math.radians(-20.0), abs=1e-6)


def test_a_reported_load_finding_leaves_the_mount_healthy(tmp_path, closing):
    """Issue 25.4: the load monitor on (the default), a 50 N rope hung in the duct by the simulator 6 s after its start
    (``--extra-load lateral:40:-30@6``) while ArduSub sweeps the pitch: the finding comes as a STATUSTEXT, and the
    mount stays healthy (no ENCODER, POWER, MOTOR, SOFTWARE or COMMS flag: arming is not refused). That a finding
    sets MOTOR_ERROR with ``mavlink.load_findings_block_arming`` is shown in virtual time (test_ardupilot_mount.py)."""
    from firmware_sim.inputs import SimInputs

    with Device(tmp_path, sim_inputs=SimInputs(later=((6.0, "lateral:40:-30"),))) as d:
        assert d.built.service.cfg.control.load_monitor
        mount = ArduPilotMount(d.port)
        closing(mount.c)
        mount.run(30.0, [], check_health=False, until=lambda: mount.info is not None and mount.status is not None)
        assert mount.info is not None, "no GIMBAL_DEVICE_INFORMATION"
        found = lambda: any(t.startswith("TVC duct fouled") for _, t in mount.texts)  # noqa: E731
        sweep = lambda t_s: [angle(10.0 * math.sin(2 * math.pi * 0.5 * t_s), 0.0)]  # noqa: E731
        mount.run(40.0, sweep, until=found)  # generous: the rope comes 6 s after the start, on a starved host later
        assert found(), mount.texts
        at = next(t for t, text in mount.texts if text.startswith("TVC duct fouled"))
        mount.run(2.0, sweep)  # the rope stays: so does the finding, reported only
        after = [f for t, f in mount.flags if t >= at]
        comms_flag = mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR  # silent legs on a host that starves the simulator
        assert len(after) >= 10 and all((f & CRITICAL & ~comms_flag) == 0 for f in after), after
        comms = f"failure_flags {mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR}"
        assert [why for _, why in mount.unhealthy if why != comms] == [], mount.unhealthy[:5]


def test_earth_frame_yaw_is_refused_and_said_without_a_fresh_vehicle_attitude(tmp_path, closing):
    with Device(tmp_path) as d:
        mount = ArduPilotMount(d.port)
        closing(mount.c)
        mount.send_vehicle_state = False
        mount.run(30.0, [], check_health=False, until=lambda: mount.info is not None and mount.status is not None)
        assert mount.info is not None
        settle(mount, [angle(6.0, 4.0)], 6.0, 4.0, "the last accepted target")
        texts, sent = [], 0
        start = time.monotonic()
        while time.monotonic() < start + 1.0:  # earth-frame targets, no AUTOPILOT_STATE_FOR_GIMBAL_DEVICE
            for flags, q, rates in (angle(5.0, 38.6, EARTH_FRAME), angle(6.0, 4.0)):
                mount.c.mav.gimbal_device_set_attitude_send(*GIMBAL, flags, q, *rates)
            sent += 1
            m = mount.c.recv_match(type=["STATUSTEXT", "GIMBAL_DEVICE_ATTITUDE_STATUS"], blocking=True, timeout=UPDATE_S)
            if m is not None and m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            elif m is not None:
                mount.status = m
        refused = lambda: d.counters().setpoints.rejected.get("mavlink_earth_frame_no_vehicle_attitude", 0)  # noqa: E731
        deadline = time.monotonic() + 10.0
        while refused() < sent and time.monotonic() < deadline:  # the counters the status carries refresh at 20 Hz
            mount.run(0.1, [angle(6.0, 4.0)], check_health=False)
        assert refused() == sent  # every one refused and counted
        assert "TVC earth-frame yaw refused: no vehicle attitude" in texts
        # the refused target does not move the thruster (38.6° taken as a body-frame yaw would turn it to the limit)
        assert math.dist(mount.reported(), (6.0, 4.0)) <= TOLERANCE_DEG, mount.reported()
        # no heading ever came: every status said delta_yaw NaN (common.xml: "NaN if unknown"), and ArduPilot's
        # driver minded none of it: the statuses were processed, the mount healthy, the body-frame target tracked
        assert len(mount.delta_yaws) >= 5 and all(math.isnan(v) for _, v in mount.delta_yaws)
        comms = f"failure_flags {mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR}"
        assert [why for _, why in mount.unhealthy if why != comms] == [], mount.unhealthy[:5]


def test_command_int_is_handled_like_command_long(tmp_path, closing):
    with Device(tmp_path) as d:
        ap = closing(Autopilot(d.port))
        discover(ap)

        def ask(kind, command, param1, state):
            """The ACK (and the information asked for), then the service's state once it is ``state`` (if given)."""
            if kind == "long":
                ap.c.mav.command_long_send(*GIMBAL, command, 0, param1, 0, 0, 0, 0, 0, 0)
            else:
                ap.c.mav.command_int_send(*GIMBAL, mav.MAV_FRAME_GLOBAL, command, 0, 0, param1, 0, 0, 0, 0, 0, 0.0)
            info = command == mav.MAV_CMD_REQUEST_MESSAGE and param1 == INFORMATION

            def done(msgs):
                acked = any(m.get_type() == "COMMAND_ACK" and m.command == command for m in msgs)
                return acked and (not info or of(msgs, "GIMBAL_DEVICE_INFORMATION"))

            msgs = ap.collect_until(done, every=lambda: ap.set_attitude(3.0, 0.0))
            msgs += ap.collect(0.05)  # a second ACK would be here
            if state is not None:
                until(lambda: d.service.core.state.value == state, 20.0)
            acks = [m.result for m in of(msgs, "COMMAND_ACK") if m.command == command]
            return acks, len(of(msgs, "GIMBAL_DEVICE_INFORMATION")), state and d.service.core.state.value

        asked = [
            (mav.MAV_CMD_REQUEST_MESSAGE, INFORMATION, None),
            (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, None),
            (mav.MAV_CMD_DO_FLIGHTTERMINATION, 1.0, "estop"),
            (mav.MAV_CMD_DO_FLIGHTTERMINATION, NAN, "estop"),  # no clear: still latched
            (mav.MAV_CMD_DO_FLIGHTTERMINATION, 0.0, "active"),
            (mav.MAV_CMD_DO_SET_SERVO, 1, None),
        ]
        answers = {kind: [ask(kind, c, p, st) for c, p, st in asked] for kind in ("long", "int")}
        assert answers["int"] == answers["long"]
        assert [a[0] for a in answers["int"]] == [
            [mav.MAV_RESULT_ACCEPTED],
            [mav.MAV_RESULT_UNSUPPORTED],
            [mav.MAV_RESULT_ACCEPTED],
            [mav.MAV_RESULT_DENIED],
            [mav.MAV_RESULT_ACCEPTED],
            [mav.MAV_RESULT_UNSUPPORTED],
        ]
        assert answers["int"][0][1] == 1 and answers["int"][2][2] == "estop" and answers["int"][4][2] == "active"


@pytest.mark.parametrize(
    "version, encoded",
    [("0.1.0", 0x00000100), ("1.2.3", 0x00030201), ("2.10.7.4", 0x04070A02), ("1.2.3.dev4", 0x04030201), ("3", 3)],
)
def test_versions_are_encoded_as_mavlink_defines_them(version, encoded):
    assert mavlink_version(version) == encoded
