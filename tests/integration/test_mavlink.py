"""The gimbal device over real UDP on loopback, with a pymavlink "autopilot" (and MAVProxy as a ground station)."""

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.support.loop_health import Mark, assert_never_held
from tests.support.rig import RunningService
from tests.support.waits import until
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

NAN = math.nan


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Device(RunningService):
    """The service with simulated actuators, its MAVLink endpoint on a free UDP port."""

    def __init__(self, tmp_path, sim_inputs=None, **mavlink):
        self.port = free_udp_port()
        super().__init__(
            tmp_path,
            {"mavlink": {"connection": f"udpin:127.0.0.1:{self.port}", "state_dir": str(tmp_path / "state"), **mavlink}},
            sim_inputs=sim_inputs,
        )

    def counters(self):
        return self.service.status().rejected


SETTLE_EXTRA_S = 30.0  # the longest a steady attitude may take to be reported on a host that starves the loop
FAIL_MOTOR = mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR


class Autopilot:
    def __init__(self, port, key=None, system=1, component=1):
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", system, component)
        if key is not None:
            self.c.setup_signing(key, sign_outgoing=True, link_id=0)
        self.heartbeat()

    def heartbeat(self):
        self.c.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)

    def set_attitude(self, pitch_deg=None, yaw_deg=None, flags=0, rates_dps=(NAN, NAN, NAN), q=None, target=(1, 154)):
        if q is None:
            q = (
                list(quaternion_from_euler(0.0, math.radians(pitch_deg), math.radians(yaw_deg)))
                if pitch_deg is not None
                else [NAN] * 4
            )
        r = [math.radians(x) if not math.isnan(x) else NAN for x in rates_dps]
        self.c.mav.gimbal_device_set_attitude_send(target[0], target[1], flags, q, r[0], r[1], r[2])

    def collect(self, seconds, every=None, period=0.02):
        """What came in ``seconds``."""
        return self.collect_until(lambda _: False, seconds, every, period)

    def collect_until(self, done, timeout_s=10.0, every=None, period=0.02):
        """What came until ``done(msgs)`` holds (checked after each message) or ``timeout_s`` passed."""
        out = []
        end = time.monotonic() + timeout_s
        nxt = time.monotonic()
        while time.monotonic() < end:
            if every is not None and time.monotonic() >= nxt:
                every()
                nxt += period
            m = self.c.recv_match(blocking=True, timeout=0.005)
            if m is not None:
                out.append(m)
                if done(out):
                    break
        return out

    def settle(self, msgs, every, pitch_deg, yaw_deg=None, tol_deg=0.3, extra_s=SETTLE_EXTRA_S):
        """``msgs`` extended with the same stream until the last reported attitude is within ``tol_deg`` of the
        target (or ``extra_s`` passed: the caller's assertion says where it was). The attitude is judged at steady
        state, whenever the host lets it get there; the time to it is the virtual-time tests' (docs/testing.md)."""

        def near(m):
            st = of(m, "GIMBAL_DEVICE_ATTITUDE_STATUS")
            if not st:
                return False
            pitch, yaw = attitude(st[-1])
            return abs(pitch - pitch_deg) <= tol_deg and (yaw_deg is None or abs(yaw - yaw_deg) <= tol_deg)

        if near(msgs):
            return msgs
        return msgs + self.collect_until(lambda m: near(msgs + m), extra_s, every=every)

    def close(self):
        self.c.close()


def of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def attitude(msg):
    _, pitch, yaw = euler_from_quaternion(tuple(msg.q))
    return math.degrees(pitch), math.degrees(yaw)


@pytest.fixture
def device(tmp_path):
    with Device(tmp_path) as d:
        yield d


def discover(ap, tries=30):
    """As ArduPilot's AP_Mount_MAVLink does: REQUEST_MESSAGE(283) about once a second until it gets the information
    (and its ACK)."""
    msgs = []
    for _ in range(tries):
        ap.c.mav.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, 283, 0, 0, 0, 0, 0, 0)
        msgs += ap.collect_until(lambda m: of(m, "GIMBAL_DEVICE_INFORMATION"), 1.0, every=ap.heartbeat, period=1.0)
        info = of(msgs, "GIMBAL_DEVICE_INFORMATION")
        if info:
            msgs += ap.collect_until(lambda m: acked(m, mav.MAV_CMD_REQUEST_MESSAGE), 1.0)
            return msgs, info[0]
    raise AssertionError("no GIMBAL_DEVICE_INFORMATION")


def acked(msgs, command):
    return [m.result for m in of(msgs, "COMMAND_ACK") if m.command == command]


def beats(msgs):
    """The device's HEARTBEATs among ``msgs``."""
    return [m for m in of(msgs, "HEARTBEAT") if m.get_srcComponent() == 154]


def statuses(msgs):
    return of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")


def test_discovery_heartbeat_and_information(device, closing):
    ap = closing(Autopilot(device.port))
    msgs, info = discover(ap)
    acks = [m for m in of(msgs, "COMMAND_ACK") if m.command == mav.MAV_CMD_REQUEST_MESSAGE]
    assert acks and acks[0].result == mav.MAV_RESULT_ACCEPTED
    ws = device.service.core.ws  # the reachable set the loop clamps to; the default mounting maps pitch → β, yaw → α
    assert info.pitch_max == pytest.approx(ws.max_tilt_exact(math.pi / 2), abs=1e-4)
    assert info.pitch_min == pytest.approx(-ws.max_tilt_exact(3 * math.pi / 2), abs=1e-4)
    assert info.yaw_max == pytest.approx(ws.max_tilt_exact(0.0), abs=1e-4)
    assert info.yaw_min == pytest.approx(-ws.max_tilt_exact(math.pi), abs=1e-4)
    assert 14.0 < math.degrees(info.pitch_max) < 20.1
    assert info.roll_min == info.roll_max == 0.0
    assert info.cap_flags & mav.GIMBAL_DEVICE_CAP_FLAGS_HAS_NEUTRAL
    hb = beats(ap.collect_until(lambda m: beats(m) and beats(m)[-1].system_status == mav.MAV_STATE_STANDBY))
    assert hb and hb[-1].type == mav.MAV_TYPE_GIMBAL and hb[-1].autopilot == mav.MAV_AUTOPILOT_INVALID
    assert hb[-1].system_status == mav.MAV_STATE_STANDBY  # ready, no setpoint yet
    ap.c.mav.command_long_send(1, 154, mav.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)
    assert acked(ap.collect_until(lambda m: acked(m, mav.MAV_CMD_DO_SET_SERVO)), mav.MAV_CMD_DO_SET_SERVO) == [
        mav.MAV_RESULT_UNSUPPORTED
    ]
    ap.close()


def test_flight_termination_is_a_latched_estop_and_param1_0_clears_it(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    steer = lambda: ap.set_attitude(5.0, 0.0)  # noqa: E731
    ap.settle([], steer, 5.0, 0.0, 0.5)
    FT = mav.MAV_CMD_DO_FLIGHTTERMINATION

    def terminate(param1, system_status=None, failure=None):
        """The ACK, then (if given) until the heartbeat says ``system_status`` and a status has ``failure`` set or not."""
        ap.c.mav.command_long_send(1, 154, FT, 0, param1, 0, 0, 0, 0, 0, 0)

        def done(m):
            if not acked(m, FT) or (system_status is not None and not (beats(m) and beats(m)[-1].system_status == system_status)):
                return False
            flags = statuses(m)[-1].failure_flags if statuses(m) else None
            return failure is None or (flags is not None and bool(flags & FAIL_MOTOR) == failure)

        msgs = ap.collect_until(done, 30.0, every=steer)
        return acked(msgs, FT), msgs

    acks, msgs = terminate(1.0, mav.MAV_STATE_EMERGENCY, True)
    assert acks == [mav.MAV_RESULT_ACCEPTED]
    assert beats(msgs)[-1].system_status == mav.MAV_STATE_EMERGENCY
    assert statuses(msgs)[-1].failure_flags & FAIL_MOTOR
    assert device.service.core.state.value == "estop"  # setpoints keep coming: it stays latched
    acks, _ = terminate(NAN)
    assert acks == [mav.MAV_RESULT_DENIED] and device.service.core.state.value == "estop"
    acks, msgs = terminate(0.0, mav.MAV_STATE_ACTIVE, False)
    assert acks == [mav.MAV_RESULT_ACCEPTED]
    assert beats(msgs)[-1].system_status == mav.MAV_STATE_ACTIVE
    ap.settle(msgs, steer, 5.0, 0.0, 0.5)  # tracking again
    ap.close()


def test_angle_rate_neutral_setpoints_and_status(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    start = time.monotonic()
    msgs = ap.collect(1.0, every=lambda: ap.set_attitude(10.0, -5.0))
    window_s = time.monotonic() - start
    assert 1 <= len(statuses(msgs)) <= 10 * window_s + 1  # 10 Hz at most; at least one
    st = statuses(ap.settle(msgs, lambda: ap.set_attitude(10.0, -5.0), 10.0, -5.0))
    pitch, yaw = attitude(st[-1])
    assert pitch == pytest.approx(10.0, abs=0.3) and yaw == pytest.approx(-5.0, abs=0.3)
    assert st[-1].failure_flags == 0
    assert beats(msgs)[-1].system_status == mav.MAV_STATE_ACTIVE
    # rate mode, yaw 8°/s: it turns the right way, about as far (exactly: tests/unit/test_ardupilot_mount.py)
    start = time.monotonic()
    msgs = ap.collect(1.0, every=lambda: ap.set_attitude(rates_dps=(0.0, 0.0, 8.0)))
    asked = 8.0 * (time.monotonic() - start)
    pitch2, yaw2 = attitude(statuses(msgs)[-1])
    assert 0.3 * asked < yaw2 - yaw < 1.5 * asked and pitch2 == pytest.approx(pitch, abs=1.0), (yaw2 - yaw, asked)
    # a yaw rate into the limit: flagged, only the axis that was cut
    at_limit = lambda m: statuses(m) and statuses(m)[-1].failure_flags & mav.GIMBAL_DEVICE_ERROR_FLAGS_AT_YAW_LIMIT  # noqa: E731
    st = statuses(ap.collect_until(at_limit, 15.0, every=lambda: ap.set_attitude(rates_dps=(0.0, 0.0, 20.0))))[-1]
    assert st.failure_flags == mav.GIMBAL_DEVICE_ERROR_FLAGS_AT_YAW_LIMIT
    assert attitude(st)[0] == pytest.approx(pitch, abs=1.0)
    msgs = ap.settle([], lambda: ap.set_attitude(flags=mav.GIMBAL_DEVICE_FLAGS_NEUTRAL), 0.0, 0.0)
    pitch3, yaw3 = attitude(statuses(msgs)[-1])
    assert abs(pitch3) < 0.3 and abs(yaw3) < 0.3
    ap.close()


def test_limits_are_flagged_and_link_loss_goes_to_neutral(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    reach_deg = math.degrees(device.service.core.ws.max_tilt_exact(math.pi / 2))
    msgs = ap.settle([], lambda: ap.set_attitude(35.0, 0.0), reach_deg, 0.0, 1.0)
    assert [m.text for m in of(msgs, "STATUSTEXT")] == ["TVC setpoints received"]  # the first ever: not "resumed"
    st = statuses(msgs)[-1]
    assert st.failure_flags & mav.GIMBAL_DEVICE_ERROR_FLAGS_AT_PITCH_LIMIT
    assert attitude(st)[0] == pytest.approx(reach_deg, abs=1.0)
    # the autopilot goes quiet: after the setpoint timeout, a STATUSTEXT and neutral
    msgs = ap.collect_until(lambda m: any("no setpoint" in t.text for t in of(m, "STATUSTEXT")), 15.0)
    assert [m.text for m in of(msgs, "STATUSTEXT")] == ["TVC no setpoint for 1s: neutral"]
    msgs = ap.settle(msgs, None, 0.0, 0.0, 0.5)
    pitch, yaw = attitude(statuses(msgs)[-1])
    assert abs(pitch) < 0.5 and abs(yaw) < 0.5
    msgs = ap.settle([], lambda: ap.set_attitude(-8.0, 6.0), -8.0, 6.0, 0.5)
    assert [m.text for m in of(msgs, "STATUSTEXT")] == ["TVC setpoints resumed"]
    pitch, yaw = attitude(statuses(msgs)[-1])
    assert pitch == pytest.approx(-8.0, abs=0.5) and yaw == pytest.approx(6.0, abs=0.5)
    ap.close()


def test_bad_input_is_counted_and_never_moves_the_thruster(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    ap.settle([], lambda: ap.set_attitude(6.0, 4.0), 6.0, 4.0)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good = ap.c.mav.gimbal_device_set_attitude_encode(1, 154, 0, list(quaternion_from_euler(0, 0.3, 0.3)), NAN, NAN, NAN)
    frame = bytearray(good.pack(ap.c.mav))
    frame[-1] ^= 0xFF  # bad CRC
    for _ in range(20):
        raw.sendto(os.urandom(40), ("127.0.0.1", device.port))
        raw.sendto(bytes(frame), ("127.0.0.1", device.port))
    raw.close()
    bad = [
        dict(q=[1.0, 0.2, 0.0, 0.0]),  # not a unit quaternion
        dict(q=[NAN] * 4, rates_dps=(NAN, NAN, NAN)),  # neither angle nor rate
        dict(q=[1.0, NAN, 0.0, 0.0]),  # half NaN
        dict(pitch_deg=15.0, yaw_deg=0.0, target=(1, 155)),  # another component
        dict(pitch_deg=15.0, yaw_deg=0.0, target=(7, 154)),  # another system
        dict(pitch_deg=15.0, yaw_deg=0.0, flags=mav.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME),
    ]

    floods = []

    def flood_bad():
        for b in bad:
            ap.set_attitude(**b)
        ap.set_attitude(6.0, 4.0)  # the autopilot's real setpoint keeps coming, 50 Hz
        floods.append(1)

    start = Mark.of(device.service.stats)
    msgs = ap.collect(1.0, every=flood_bad)
    n = len(floods)
    counts = lambda: device.counters().setpoints.rejected  # noqa: E731  (refreshed at 20 Hz)
    deadline = time.monotonic() + 10.0
    while counts().get("mavlink_earth_frame_no_vehicle_attitude", 0) < n and time.monotonic() < deadline:
        msgs += ap.collect(0.1, every=lambda: ap.set_attitude(6.0, 4.0))
    msgs = ap.settle(msgs, lambda: ap.set_attitude(6.0, 4.0), 6.0, 4.0)
    stats = device.service.stats
    ap.close()  # before the assertions: a failed one must not leave the sockets to the next test's warnings
    pitch, yaw = attitude(statuses(msgs)[-1])
    assert pitch == pytest.approx(6.0, abs=0.3) and yaw == pytest.approx(4.0, abs=0.3)
    c = device.counters()
    sp = c.setpoints.rejected
    # each refused as what it is, every one of them (a lost datagram is no refusal)
    assert sp["mavlink_not_unit_quaternion"] == n and sp["mavlink_no_valid_attitude"] == 2 * n
    assert sp["mavlink_earth_frame_no_vehicle_attitude"] == n  # no AUTOPILOT_STATE_FOR_GIMBAL_DEVICE
    assert c.mavlink["not_for_me"] == 2 * n and c.mavlink["bad_data"] >= 20
    assert_never_held(stats, start)  # the flood does not hold the loop


def test_parameters_list_set_refuse_and_persist(tmp_path, closing):
    with Device(tmp_path) as d:
        ap = closing(Autopilot(d.port))
        discover(ap)
        ap.c.mav.param_request_list_send(1, 154)
        listed = lambda m: of(m, "PARAM_VALUE") and len(of(m, "PARAM_VALUE")) >= of(m, "PARAM_VALUE")[0].param_count  # noqa: E731
        values = {m.param_id: m for m in of(ap.collect_until(listed), "PARAM_VALUE")}
        assert {"TVC_KP", "TVC_KI", "TVC_RATE_MAX", "TVC_SP_TMO", "TVC_ATT_HZ"} <= set(values)
        assert values["TVC_KP"].param_count == len(values) and values["TVC_KP"].param_value == 3.0
        ap.c.mav.param_set_send(1, 154, b"TVC_RATE_MAX", 30.0, mav.MAV_PARAM_TYPE_REAL32)
        ap.c.mav.param_set_send(1, 154, b"TVC_KP", 500.0, mav.MAV_PARAM_TYPE_REAL32)  # beyond [0, 20]
        got = ap.collect_until(lambda m: len(of(m, "PARAM_VALUE")) >= 2)
        answers = {m.param_id: m.param_value for m in of(got + ap.collect(0.1), "PARAM_VALUE")}
        assert answers == {"TVC_RATE_MAX": 30.0, "TVC_KP": 3.0}  # the refused one answers the value in force
        applied = lambda: d.service.core.limiter.rate_max == pytest.approx(math.radians(30.0))  # noqa: E731
        assert until(applied, 10.0), d.service.core.limiter.rate_max  # applied to the loop
        ap.close()
    with Device(tmp_path) as d:  # a restart keeps the tuned value
        ap = closing(Autopilot(d.port))
        ap.c.mav.param_request_read_send(1, 154, b"TVC_RATE_MAX", -1)
        got = of(ap.collect_until(lambda m: of(m, "PARAM_VALUE"), every=ap.heartbeat, period=0.3), "PARAM_VALUE")
        assert got and got[0].param_value == 30.0
        assert until(lambda: d.service.core.cfg.control.tilt_rate_max_deg_s == 30.0, 10.0)  # at the loop's first ticks
        ap.close()


def test_the_field_tilt_limit_narrows_setpoints_and_the_reported_limits_and_never_widens_them(tmp_path, closing):
    with Device(tmp_path) as d:
        ap = closing(Autopilot(d.port))
        _, info = discover(ap)
        assert math.degrees(info.pitch_max) > 15.0
        ap.c.mav.param_set_send(1, 154, b"TVC_TILT_MAX", 25.0, mav.MAV_PARAM_TYPE_REAL32)  # beyond the configured 20°
        ap.c.mav.param_set_send(1, 154, b"TVC_TILT_MAX", 10.0, mav.MAV_PARAM_TYPE_REAL32)
        got = ap.collect_until(lambda m: len(of(m, "PARAM_VALUE")) >= 2)
        answers = [m.param_value for m in of(got + ap.collect(0.1), "PARAM_VALUE") if m.param_id == "TVC_TILT_MAX"]
        assert answers == [20.0, 10.0]  # the refused one answers the value in force
        st = statuses(ap.settle([], lambda: ap.set_attitude(15.0, 0.0), 10.0, tol_deg=0.5))[-1]
        assert attitude(st)[0] == pytest.approx(10.0, abs=0.5)
        assert st.failure_flags == mav.GIMBAL_DEVICE_ERROR_FLAGS_AT_PITCH_LIMIT
        _, info = discover(ap)
        assert math.degrees(info.pitch_max) == pytest.approx(10.0, abs=1e-3)
        assert math.degrees(info.yaw_min) == pytest.approx(-10.0, abs=1e-3)
        ap.close()
    with Device(tmp_path) as d:  # persisted: in force from the start
        assert d.service.params.get("TVC_TILT_MAX") == 10.0
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and getattr(d.service.status(), "tilt_max_deg", None) != pytest.approx(10.0):
            time.sleep(0.05)
        assert d.service.status().tilt_max_deg == pytest.approx(10.0)


def test_signing_required_rejects_unsigned_and_wrong_keys_and_persists_the_timestamp(tmp_path, closing):
    key = bytes(range(32))
    (tmp_path / "key.hex").write_text(key.hex())
    opts = {"signing_key_file": str(tmp_path / "key.hex"), "signing_required": True}
    with Device(tmp_path, **opts) as d:
        signed = closing(Autopilot(d.port, key=key))
        discover(signed)
        msgs = signed.settle([], lambda: signed.set_attitude(8.0, 0.0), 8.0)
        assert attitude(of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1])[0] == pytest.approx(8.0, abs=0.3)
        assert all(m.get_signed() for m in msgs)
        unsigned = closing(Autopilot(d.port))
        wrong = closing(Autopilot(d.port, key=bytes(32)))

        def both() -> None:
            unsigned.set_attitude(-10.0, 0.0)
            wrong.set_attitude(-10.0, 0.0)
            signed.set_attitude(8.0, 0.0)
            unsigned.c.mav.param_set_send(1, 154, b"TVC_KP", 1.0, mav.MAV_PARAM_TYPE_REAL32)

        sent = []
        msgs = signed.collect(1.0, every=lambda: both() or sent.append(1))
        gimbal = d.built.mavlink
        wrong_keyed = lambda: gimbal.snapshot_counters()["bad_signature"] >= len(sent)  # noqa: E731
        msgs = signed.settle(msgs + signed.collect_until(lambda _: wrong_keyed(), 10.0), both, 8.0, tol_deg=0.5)
        assert attitude(statuses(msgs)[-1])[0] == pytest.approx(8.0, abs=0.5)
        assert d.service.params.get("TVC_KP") == 3.0
        m = gimbal.snapshot_counters()
        assert m["bad_signature"] >= len(sent) and m["signing_rejected"] >= 3 * len(sent), (m, len(sent))
        for a in (signed, unsigned, wrong):
            a.close()
    first = int((tmp_path / "state" / "signing_timestamp").read_text())
    with Device(tmp_path, **opts) as d:
        signed = closing(Autopilot(d.port, key=key))
        discover(signed)
        signed.close()
    assert int((tmp_path / "state" / "signing_timestamp").read_text()) > first


@pytest.mark.skipif(
    shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) is None,
    reason="MAVProxy is not installed (pip install mavproxy; ./test installs it)",
)
def test_mavproxy_lists_and_sets_parameters(tmp_path):
    """MAVProxy as a ground station, driven through its console: each command once the answer to the one before came."""
    with Device(tmp_path) as d:
        cmd = [
            f"{os.path.dirname(sys.executable)}/mavproxy.py",
            f"--master=udpout:127.0.0.1:{d.port}",
            "--source-system=255",
            "--source-component=190",
            "--target-system=1",
            "--target-component=154",
            "--no-state",
            "--default-modules=param",
            "--cmd=set param_ftp 0",
        ]
        env = {**os.environ, "HOME": str(tmp_path), "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path, env=env
        )
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.extend(iter(p.stdout.readline, "")), daemon=True)
        reader.start()
        said = lambda *words: until(lambda: all(w in "".join(out) for w in words), 60.0)  # noqa: E731
        try:
            assert said("Detected vehicle 1:154", "parameters"), "".join(out)[-3000:]  # MAVProxy fetched them all
            p.stdin.write("param show TVC*\n")
            p.stdin.flush()
            assert said("TVC_KP", "TVC_SP_TMO"), "".join(out)[-3000:]
            p.stdin.write("param set TVC_KI 12\n")
            p.stdin.flush()
            assert until(lambda: d.service.params.get("TVC_KI") == 12.0, 30.0), "".join(out)[-3000:]
            shown = len(out)

            def shows_12():  # MAVProxy's own table takes the value from the device's answer: asked again until then
                p.stdin.write("param show TVC_KI\n")
                p.stdin.flush()
                return until(lambda: "TVC_KI 12.0" in " ".join("".join(out[shown:]).split()), 2.0)

            assert until(shows_12, 60.0, poll_s=0.0), "".join(out)[-3000:]
        finally:
            p.stdin.close()
            p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            reader.join(5)
            p.stdout.close()


@pytest.mark.parametrize("content, says", [(None, "cannot read"), ("not hex", "64 hex digits"), ("00" * 16, "found 16")])
def test_a_bad_signing_key_file_is_a_configuration_error_naming_the_key(tmp_path, content, says):
    key = tmp_path / "key.hex"
    if content is not None:
        key.write_text(content)
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text(f'[mavlink]\nconnection = "udpin:127.0.0.1:0"\nsigning_key_file = "{key}"\nstate_dir = "{tmp_path}"\n')
    r = subprocess.run(
        [sys.executable, "-m", "tvc", "run", "--with-sim", "--config", str(vehicle), "--duration-s", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "tvc: configuration error: mavlink.signing_key_file:" in r.stderr and says in r.stderr


def test_tvc_run_process_with_mavlink_override(tmp_path, closing):
    """The autopilot and `tvc run --with-sim --mavlink ...` as separate processes, as on the vehicle."""
    port = free_udp_port()
    with (tmp_path / "run.log").open("w") as log:
        p = subprocess.Popen(
            [sys.executable, "-m", "tvc", "run", "--with-sim", "--mavlink", f"udpin:127.0.0.1:{port}"], stderr=log, cwd=tmp_path
        )
    ap = closing(Autopilot(port))
    try:
        _, info = discover(ap)
        assert info.get_srcComponent() == 154
        msgs = ap.settle([], lambda: ap.set_attitude(-6.0, 9.0), -6.0, 9.0, 0.4)
        pitch, yaw = attitude(of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1])
        assert pitch == pytest.approx(-6.0, abs=0.4) and yaw == pytest.approx(9.0, abs=0.4)
        p.terminate()
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        ap.close()


@pytest.fixture
def monitored(tmp_path):
    """The device with the load monitor on (the default) and its findings blocking arming (not the default: by default
    a finding is reported only, which test_ardupilot_driver.py shows leaves ArduPilot's mount healthy)."""
    d = Device(tmp_path, load_findings_block_arming=True)
    d.overrides["control"] = {"load_monitor": True, "load_monitor_process": False}  # in the loop: its detector is here
    with d:
        yield d


def test_a_load_fault_is_a_statustext_and_the_motor_flag_and_the_thruster_goes_on(monitored, tmp_path, closing):
    """The load monitor's finding (here put into its detector, as it would find a rope: tests/unit/control/test_fouling.py
    finds them in virtual time) reaches MAVLink: a STATUSTEXT and, with ``mavlink.load_findings_block_arming``,
    MOTOR_ERROR while it lasts; the thruster stays active."""
    from tvc.control.status import Fault
    from tvc.faults import FaultKind

    ap = closing(Autopilot(monitored.port))
    discover(ap)
    steer = lambda: ap.set_attitude(6.0, 4.0)  # noqa: E731
    ap.settle([], steer, 6.0, 4.0, 0.5)
    assert monitored.service.loads is not None
    monitored.service.loads.detector.findings[3] = Fault(FaultKind.DUCT_FOULING, None, "lateral 21 N (i 0, j 21)")
    flagged_ = lambda m: [s for s in statuses(m) if s.failure_flags & FAIL_MOTOR]  # noqa: E731
    msgs = ap.collect_until(lambda m: of(m, "STATUSTEXT") and flagged_(m), 10.0, every=steer)
    msgs += ap.collect(0.3, every=steer)
    texts = [m.text for m in of(msgs, "STATUSTEXT")]
    assert texts == ["TVC duct fouled: lateral 21 N (i 0, j 21)"]
    assert of(msgs, "STATUSTEXT")[0].severity == mav.MAV_SEVERITY_WARNING
    flagged = [
        m for m in of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS") if m.failure_flags & mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
    ]
    assert flagged
    pitch, yaw = attitude(of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1])
    assert pitch == pytest.approx(6.0, abs=0.5) and yaw == pytest.approx(4.0, abs=0.5)  # reported only: still tracking
    assert monitored.service.status().state.value == "active"
    logged = [json.loads(line) for line in (tmp_path / "tvc.log").read_text().splitlines() if "duct_fouling" in line]
    fault = next(e for e in logged if e.get("event") == "fault")
    assert fault["kind"] == "duct_fouling" and fault["action"] == "report" and fault["level"] == "warning"
    # nothing in the duct really: the detector's test stays quiet, and after its clear time the finding is withdrawn
    cleared = lambda m: statuses(m) and not statuses(m)[-1].failure_flags & FAIL_MOTOR  # noqa: E731
    msgs = ap.collect_until(cleared, 30.0, every=steer)
    assert cleared(msgs) and not of(msgs, "STATUSTEXT")
    ap.close()
