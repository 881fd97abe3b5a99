"""Issue 15's value-level defects of the gimbal device, over real UDP on loopback with a pymavlink autopilot.

The device runs on its own, as in the service, with the loop's status record and the e-stop/clear requests
replaced by plain values and counters, so every case is exact and fast: DO_FLIGHTTERMINATION values (15.1),
hostile values in every field of the messages it handles (15.4), parameter bounds in float32 (15.5), no
status before an estimate and never a non-finite field (15.6), refusals logged rate-limited (15.7).
"""

import io
import json
import math
import random
import socket
import struct
import time
from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_mavlink import Autopilot, free_udp_port, of
from tvc.config import load_config
from tvc.control.params import wire_float
from tvc.control.setpoint import SetpointMode
from tvc.control.status import (
    ActuatorView,
    EstimateView,
    Fault,
    HeartbeatView,
    LimitedView,
    ServiceState,
    TickCounters,
    TickStatus,
)
from tvc.faults import FaultKind
from tvc.io.log import EventLog
from tvc.io.mailbox import SetpointMailbox
from tvc.io.mavlink.device import GimbalDevice
from tvc.io.param_store import ParamStore
from tvc.mechanism.spatial import quaternion_from_euler

NAN, INF = math.nan, math.inf
DEG = math.pi / 180
ESTIMATE = EstimateView(4.0, -3.0, 0.0, (0.0, 0.0, 330.0), 0.0)


def status(state=ServiceState.ACTIVE, estimate=None, faults=(), limited=None, fresh=False):
    """A loop status record as the device reads it."""
    return TickStatus(
        state,
        tuple(faults),
        fresh,
        1.0,
        20.0,
        tuple(ActuatorView(i, False) for i in range(3)),
        tuple(HeartbeatView(i, False) for i in range(3)),
        TickCounters(),
        limited=limited,
        estimate=estimate,
    )


class Bench:
    """The device alone: the status it reports is ``self.record``; e-stop and clear requests are counted."""

    def __init__(self, tmp_path, ws):
        self.port = free_udp_port()
        self.cfg = load_config(
            overrides={"mavlink": {"connection": f"udpin:127.0.0.1:{self.port}", "state_dir": str(tmp_path / "state")}}
        )
        self.record = None
        self.mailbox = SetpointMailbox()
        self.params = ParamStore(self.cfg.control, self.cfg.mavlink.status_rate_hz, tmp_path / "params.json", 20.0)
        self.estops, self.clears = [], []
        self.logged = io.StringIO()
        self.device = GimbalDevice(
            self.cfg,
            self.mailbox,
            lambda: self.record,
            ws,
            self.params,
            lambda: self.estops.append(1),
            lambda: self.clears.append(1),
            EventLog("mavlink", self.logged),
        )

    def __enter__(self):
        self.device.start()
        self.ap = Autopilot(self.port)
        return self

    def __exit__(self, *exc):
        self.ap.close()
        self.device.stop()

    def command(self, command, *params):
        """Send a COMMAND_LONG and return the result of its ACK (None if none came within 3 s)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.ap.c.mav.command_long_send(1, 154, command, 0, *p)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            m = self.ap.c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
            if m is not None and m.command == command:
                return m.result
        return None

    def wait_for(self, predicate, timeout_s=3.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not predicate():
            time.sleep(0.005)
        return predicate()

    def log_records(self):
        return [json.loads(line) for line in self.logged.getvalue().splitlines()]


@pytest.fixture
def bench(tmp_path, ws):
    with Bench(tmp_path, ws) as b:
        yield b


# ---------------------------------------------------------------------------------------------- 15.1
@pytest.mark.parametrize(
    "param1, result, acts",
    [
        (1.0, mav.MAV_RESULT_ACCEPTED, "estop"),
        (0.5000001, mav.MAV_RESULT_ACCEPTED, "estop"),
        (3.0e38, mav.MAV_RESULT_ACCEPTED, "estop"),
        (0.0, mav.MAV_RESULT_ACCEPTED, "clear"),
        (-0.0, mav.MAV_RESULT_ACCEPTED, "clear"),
        (0.5, mav.MAV_RESULT_DENIED, None),  # MAVLink: terminate only if > 0.5
        (0.49, mav.MAV_RESULT_DENIED, None),
        (0.3, mav.MAV_RESULT_DENIED, None),
        (-1.0, mav.MAV_RESULT_DENIED, None),
        (1e-45, mav.MAV_RESULT_DENIED, None),  # a denormal is not exactly 0
        (NAN, mav.MAV_RESULT_DENIED, None),
        (INF, mav.MAV_RESULT_DENIED, None),
        (-INF, mav.MAV_RESULT_DENIED, None),
    ],
)
def test_flight_termination_acts_only_on_unambiguous_values(bench, param1, result, acts):
    assert bench.command(mav.MAV_CMD_DO_FLIGHTTERMINATION, param1) == result
    assert (len(bench.estops), len(bench.clears)) == {"estop": (1, 0), "clear": (0, 1), None: (0, 0)}[acts]
    if acts is None:
        assert bench.device.counters["flight_termination_ambiguous"] == 1


# ---------------------------------------------------------------------------------------------- 15.4
@pytest.mark.parametrize("param1", [NAN, INF, -INF, -1.0, 283.5, float(1 << 24), 1e30])
def test_request_message_with_an_invalid_id_is_denied(bench, param1):
    assert bench.command(mav.MAV_CMD_REQUEST_MESSAGE, param1) == mav.MAV_RESULT_DENIED
    assert bench.device.counters["request_message_invalid"] == 1 and bench.device.counters["internal_errors"] == 0


def test_request_message_valid_ids(bench):
    assert bench.command(mav.MAV_CMD_REQUEST_MESSAGE, 283.0) == mav.MAV_RESULT_ACCEPTED
    assert bench.ap.c.recv_match(type="GIMBAL_DEVICE_INFORMATION", blocking=True, timeout=1.0) is not None
    assert bench.command(mav.MAV_CMD_REQUEST_MESSAGE, 0.0) == mav.MAV_RESULT_UNSUPPORTED  # a real id it does not serve


@pytest.mark.parametrize(
    "pitch_deg, yaw_deg, refused",
    [
        (0.0, 180.0, True),  # straight back: no direction to turn towards
        (0.0, 179.0, False),  # back and a little right: turned right as far as it goes
        (45.0, 89.0, False),  # diverged to -51931° on e76c776
        (0.0, 89.999, False),  # near-lateral: ZeroDivisionError on e76c776
        (0.0, -90.0, False),
        (90.0, 0.0, False),
        (-89.0, 135.0, False),
    ],
)
def test_set_attitude_far_off_the_thrust_axis_is_turned_into_the_cone_or_refused(bench, ws, pitch_deg, yaw_deg, refused):
    q = list(quaternion_from_euler(0.0, pitch_deg * DEG, yaw_deg * DEG))
    bench.ap.c.mav.gimbal_device_set_attitude_send(1, 154, 0, q, NAN, NAN, NAN)
    if refused:
        assert bench.wait_for(lambda: bench.mailbox.rejected["mavlink_no_thrust_direction"] == 1)
        assert bench.mailbox.latest() is None
    else:
        assert bench.wait_for(lambda: bench.mailbox.latest() is not None)
        sp = bench.mailbox.latest()
        assert sp.mode == SetpointMode.ANGLE and math.isfinite(sp.alpha_rad) and math.isfinite(sp.beta_rad)
        assert math.hypot(sp.alpha_rad, sp.beta_rad) <= ws.reach_rad() + 2 * DEG  # at the cone, for the loop's clamp
        assert not ws.clamp(sp.alpha_rad, sp.beta_rad).clamped or math.hypot(sp.alpha_rad, sp.beta_rad) > 15 * DEG
    assert bench.device.counters["internal_errors"] == 0 and not any(k.endswith("_invalid") for k in bench.mailbox.rejected)


HOSTILE = [NAN, INF, -INF, 0.0, -0.0, 1e-45, -1e-45, 3.4e38, -3.4e38, 0.5, 1.0, -1.0, 283.0, 1e10]


def _value(rng):
    return rng.choice(HOSTILE) if rng.random() < 0.7 else rng.uniform(-1e3, 1e3)


def test_hostile_values_in_every_field_never_reach_the_catch_all(bench):
    """A seeded run of 3,000 well-formed messages whose every numeric field takes hostile values (NaN, ±inf,
    denormals, ±float32 max, boundaries): no handler raises, every COMMAND_LONG is answered, no
    parameter takes a value outside its range, and every setpoint that reaches the mailbox is finite."""
    rng = random.Random(15)
    bench.record = status(estimate=ESTIMATE, limited=LimitedView(3.0, -2.0, False, False, (3.0, -2.0)))
    commands = sent_commands = 0
    before = {n: bench.params.get(n) for n in bench.params.names()}
    ids = [n.encode() for n in bench.params.names()] + [b"", b"X" * 16, b"\xff\xfe", b"TVC_KP\x00junk"]
    sp_seen = []
    bench.mailbox.listeners.append(sp_seen.append)
    acks = []

    def drain(seconds):
        got, end = [], time.monotonic() + seconds
        while True:
            msg = bench.ap.c.recv_match(blocking=False)
            if msg is None:
                if time.monotonic() >= end:
                    return got
                time.sleep(0.001)
            elif msg.get_type() == "COMMAND_ACK":
                got.append(msg)

    for i in range(3000):
        kind = i % 5
        m = bench.ap.c.mav
        if kind == 0:
            cmd = rng.choice([mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_DO_FLIGHTTERMINATION, rng.randrange(0, 65536)])
            m.command_long_send(1, 154, cmd, rng.randrange(256), *[_value(rng) for _ in range(7)])
            sent_commands += 1
        elif kind == 1:
            q = (
                [_value(rng) for _ in range(4)]
                if rng.random() < 0.5
                else list(quaternion_from_euler(*(rng.uniform(-4.0, 4.0) for _ in range(3))))  # unit, any direction
            )
            if rng.random() < 0.3:
                q = [NAN] * 4
            flags = rng.choice([0, 1, 2, 28, 32, 64, 0xFFFF, rng.randrange(65536)])
            m.gimbal_device_set_attitude_send(1, 154, flags, q, _value(rng), _value(rng), _value(rng))
        elif kind == 2:
            value = _value(rng)
            m.param_set_send(1, 154, rng.choice(ids), value, rng.randrange(256))
        elif kind == 3:
            m.param_request_read_send(1, 154, rng.choice(ids), rng.randrange(-32768, 32768))
        elif rng.random() < 0.1:  # a list request answers with every parameter
            m.param_request_list_send(rng.choice([1, 0, 9]), rng.choice([154, 0, 1]))
        if i % 25 == 24:  # paced, and the answers read as they come: no kernel buffer drops what the test counts
            acks += drain(0.01)
    end = time.monotonic() + 5.0
    while time.monotonic() < end and len(acks) < sent_commands:
        acks += drain(0.1)
    counters = bench.device.counters
    assert counters["internal_errors"] == 0, bench.logged.getvalue()[-2000:]
    assert len(acks) == sent_commands  # every command answered
    for name in bench.params.names():
        lo, hi = bench.params.range(name)
        assert lo <= bench.params.get(name) <= hi
        commands += bench.params.get(name) != before[name]
    assert commands > 0  # some valid values were among them and were taken
    assert sp_seen and all(
        all(math.isfinite(v) for v in (s.alpha_rad, s.beta_rad, s.alpha_rate_rads, s.beta_rate_rads)) for s in sp_seen
    )
    assert not any(k.endswith("_invalid") for k in bench.mailbox.rejected)  # every refusal has its own reason


# ---------------------------------------------------------------------------------------------- 15.5
def test_the_documented_minimum_of_the_feedback_timeout_is_accepted_over_mavlink(bench):
    bench.ap.c.mav.param_set_send(1, 154, b"TVC_FB_TMO", 0.01, mav.MAV_PARAM_TYPE_REAL32)
    answer = bench.ap.c.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
    assert answer is not None and answer.param_id == "TVC_FB_TMO" and answer.param_value == wire_float(0.01)
    assert bench.params.get("TVC_FB_TMO") == 0.01 and bench.device.counters["param_refused"] == 0


# ---------------------------------------------------------------------------------------------- 15.6
def _statuses(bench, seconds):
    return of(bench.ap.collect(seconds, every=bench.ap.heartbeat, period=0.3), "GIMBAL_DEVICE_ATTITUDE_STATUS")


HEADING_FIELDS = ("delta_yaw", "delta_yaw_velocity")  # the vehicle's heading: NaN while unknown (common.xml)


def _all_finite(msg):
    """Every field finite, and the heading fields NaN (no AUTOPILOT_STATE_FOR_GIMBAL_DEVICE here)."""
    d = msg.to_dict()
    values = [v for k, v in d.items() if isinstance(v, float) and k not in HEADING_FIELDS]
    values += list(msg.q)
    return all(math.isfinite(v) for v in values) and all(math.isnan(d[k]) for k in HEADING_FIELDS)


def test_no_status_before_an_estimate_and_never_a_non_finite_field_but_the_unknown_heading(bench):
    bench.record = status(ServiceState.WAITING)
    first = bench.ap.collect(1.2, every=bench.ap.heartbeat, period=0.3)
    assert of(first, "HEARTBEAT")  # the device is there and talking ...
    assert not of(first, "GIMBAL_DEVICE_ATTITUDE_STATUS")  # ... but says nothing about an attitude it does not know
    bench.record = status(estimate=ESTIMATE, fresh=True)
    st = _statuses(bench, 2.0)
    assert 2 <= len(st) <= 21 and all(_all_finite(m) for m in st)  # 10 Hz at most, every one finite
    pitch, yaw = bench.device.map.attitude_for(ESTIMATE.alpha_deg * DEG, ESTIMATE.beta_deg * DEG)
    assert list(st[-1].q) == pytest.approx(quaternion_from_euler(0.0, pitch, yaw), abs=1e-6)
    assert st[-1].angular_velocity_y == pytest.approx(0.0, abs=1e-6)  # it does not move
    # the estimate is lost (FK failure): the last attitude, flagged, still finite
    bench.record = status(ServiceState.HOLD, faults=[Fault(FaultKind.FK_FAILURE, None, "x")])
    st = _statuses(bench, 0.6)
    assert st and all(_all_finite(m) for m in st)
    assert st[-1].failure_flags & mav.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
    assert list(st[-1].q) == pytest.approx(quaternion_from_euler(0.0, pitch, yaw), abs=1e-6)


def test_delta_yaw_is_the_vehicle_heading_while_known_and_nan_before_and_after(bench):
    """common.xml: delta_yaw is NaN if unknown. Known: AUTOPILOT_STATE_FOR_GIMBAL_DEVICE of the last 0.5 s."""
    bench.record = status(estimate=ESTIMATE, fresh=True)
    before = _statuses(bench, 0.5)
    heading = math.radians(32.6)
    q = list(quaternion_from_euler(0.0, 0.0, heading))

    def vehicle():
        bench.ap.c.mav.autopilot_state_for_gimbal_device_send(1, 0, 0, q, 0, NAN, NAN, NAN, 0, NAN, 0, 0, 0.25)

    known = of(bench.ap.collect(1.0, every=vehicle, period=0.02), "GIMBAL_DEVICE_ATTITUDE_STATUS")[3:]
    after = _statuses(bench, 1.0)[-3:]  # the vehicle state goes stale 0.5 s after the last one
    assert before and after and known
    assert all(math.isnan(m.delta_yaw) and math.isnan(m.delta_yaw_velocity) for m in before + after)
    assert all(m.delta_yaw == pytest.approx(heading, abs=1e-6) and m.delta_yaw_velocity == 0.25 for m in known)


def test_the_status_angular_velocity_is_the_change_of_the_estimate(bench):
    bench.record = status(estimate=ESTIMATE, fresh=True)
    t0 = time.monotonic()

    def move():
        bench.record = status(estimate=replace(ESTIMATE, beta_deg=5.0 * (time.monotonic() - t0)), fresh=True)  # 5°/s in β

    st = of(bench.ap.collect(1.5, every=move, period=0.01), "GIMBAL_DEVICE_ATTITUDE_STATUS")
    rates = [m.angular_velocity_y for m in st[3:]]  # pitch ≈ β in the default mounting
    assert rates and sum(rates) / len(rates) == pytest.approx(5.0 * DEG, rel=0.2)


# ---------------------------------------------------------------------------------------------- 15.7
REFUSED = [
    ("param_refused", lambda m: m.param_set_send(1, 154, b"TVC_KP", 500.0, mav.MAV_PARAM_TYPE_REAL32)),
    ("param_unknown", lambda m: m.param_set_send(1, 154, b"NO_SUCH", 1.0, mav.MAV_PARAM_TYPE_REAL32)),
    ("unsupported_command", lambda m: m.command_long_send(1, 154, mav.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)),
    (
        "flight_termination_ambiguous",
        lambda m: m.command_long_send(1, 154, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 0.3, 0, 0, 0, 0, 0, 0),
    ),
    ("request_message_invalid", lambda m: m.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, NAN, 0, 0, 0, 0, 0, 0)),
    ("not_for_me", lambda m: m.param_set_send(7, 154, b"TVC_KP", 1.0, mav.MAV_PARAM_TYPE_REAL32)),
    ("mavlink_not_unit_quaternion", lambda m: m.gimbal_device_set_attitude_send(1, 154, 0, [1.0, 0.2, 0, 0], NAN, NAN, NAN)),
    ("mavlink_no_valid_attitude", lambda m: m.gimbal_device_set_attitude_send(1, 154, 0, [NAN] * 4, NAN, NAN, NAN)),
    (
        "mavlink_earth_frame_no_vehicle_attitude",
        lambda m: m.gimbal_device_set_attitude_send(1, 154, 64, [1.0, 0, 0, 0], NAN, NAN, NAN),
    ),
    ("mavlink_rate_out_of_range", lambda m: m.gimbal_device_set_attitude_send(1, 154, 0, [NAN] * 4, 0.0, 1e6, 0.0)),
]


def _refused_so_far(bench):
    not_refusals = ("datagrams", "reads", "vehicle_state", "messages", "flood_cycles")  # the transport's own tallies
    refused = sum(v for k, v in bench.device.counters.items() if k not in not_refusals)
    return refused + sum(bench.mailbox.rejected.values())


def test_ten_thousand_refused_datagrams_make_a_handful_of_log_lines_with_the_suppressed_count(bench):
    bench.device.refusal_log_interval_s = 0.5  # 10 s in service; shorter here so that the run shows a few periods
    per_reason = 1000
    start = time.monotonic()
    for i in range(per_reason):
        for _, send in REFUSED:
            send(bench.ap.c.mav)
        sent = (i + 1) * len(REFUSED)
        if i % 10 == 9:  # paced by what the device has taken (the kernel's buffer would drop a burst)
            assert bench.wait_for(lambda n=sent: _refused_so_far(bench) >= n, 5.0), (_refused_so_far(bench), sent)
    assert _refused_so_far(bench) == per_reason * len(REFUSED)
    elapsed = time.monotonic() - start
    refusals = [r for r in bench.log_records() if r.get("reason")]
    by_reason = {}
    for r in refusals:
        by_reason.setdefault(r["reason"], []).append(r)
    # one record per reason at once, then one per reason and interval at most
    periods = int(elapsed / bench.device.refusal_log_interval_s) + 2
    assert len(refusals) <= len(REFUSED) * periods, (len(refusals), elapsed)
    assert len(refusals) < 0.01 * per_reason * len(REFUSED)
    for reason, _ in REFUSED:
        records = by_reason[f"mavlink_{reason}" if not reason.startswith("mavlink_") else reason]
        assert records[0]["count"] == 1 and records[0]["suppressed"] == 0
        # every record accounts for all that came before it: logged ones plus the suppressed
        assert all(r["count"] == sum(x["suppressed"] for x in records[: k + 1]) + k + 1 for k, r in enumerate(records))
    # after a quiet interval, one more of each: its record carries the whole count
    time.sleep(bench.device.refusal_log_interval_s)
    for _, send in REFUSED:
        send(bench.ap.c.mav)
    assert bench.wait_for(lambda: _refused_so_far(bench) >= (per_reason + 1) * len(REFUSED), 5.0)
    time.sleep(0.05)
    last = {}
    for r in bench.log_records():
        if r.get("reason"):
            last[r["reason"]] = r
    for reason, _ in REFUSED:
        key = f"mavlink_{reason}" if not reason.startswith("mavlink_") else reason
        assert last[key]["count"] == per_reason + 1 and last[key]["suppressed"] > 0


def test_garbage_datagrams_are_counted_and_logged_rate_limited(bench):
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(7)
    for i in range(500):
        raw.sendto(bytes([0xFD]) + rng.randbytes(rng.randrange(1, 60)) + struct.pack("<H", i), ("127.0.0.1", bench.port))
        if i % 50 == 49:
            time.sleep(0.01)
    raw.close()
    c = bench.device.counters
    assert bench.wait_for(lambda: c["bad_data"] + c["truncated_datagram"] + c["unknown_message"] >= 100), dict(c)
    time.sleep(0.2)
    assert len([r for r in bench.log_records() if r.get("reason") == "mavlink_bad_data"]) <= 1
    assert bench.device.counters["internal_errors"] == 0
