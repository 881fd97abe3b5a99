"""ArduPilot's mount driver against the gimbal device and the driver in virtual time: the product's own message
handling (``GimbalDevice``, its gimbal map, its attitude status) on an in-memory link, the rig's control core and
simulator at 200 Hz, ArduPilot's 50 Hz update as tests/integration/test_ardupilot_driver.py plays it over UDP.

What the real-time test can only bound on a host's clock is judged here exactly: the reported attitudes of every
targeting mode (angle, body- and earth-frame yaw, retract as 4.5/4.6 and master send it, neutral) and the travel
of ArduSub's 30 °/s buttons in rate mode.
"""

from __future__ import annotations

import io
import itertools
import math
from collections import Counter, deque
from contextlib import nullcontext

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.support.rig import Rig
from tvc.io.log import EventLog
from tvc.io.mavlink.device import GimbalDevice
from tvc.io.param_store import ParamStore
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

NAN = math.nan
GIMBAL = (1, 154)
EARTH_FRAME = mav.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mav.GIMBAL_DEVICE_FLAGS_PITCH_LOCK | mav.GIMBAL_DEVICE_FLAGS_YAW_LOCK
RC_RATE_DEG_S = 30.0  # MNT1_RC_RATE: ArduSub's tilt/pan buttons
UPDATE_TICKS = 4  # ArduPilot's 50 Hz mount update at the loop's 200 Hz
STATUS_TICKS = 20  # the device's 10 Hz attitude status
TOLERANCE_DEG = 0.02  # the reported attitude against the target, 1.5 s after it was sent


class MemoryLink:
    """The device's link (``tvc.io.mavlink.link.Link``) in memory: datagrams in, everything written out."""

    datagrams = True

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.inbox: deque[bytes] = deque()
        self.out = bytearray()

    def receive(self):
        return (self.inbox.popleft(), ("127.0.0.1", 14550)) if self.inbox else None

    def heard(self, addr) -> None:
        pass

    def hold_peers(self, now_ns) -> None:
        pass

    def write(self, buf: bytes) -> None:
        self.out += buf

    def replying(self, addr):
        return nullcontext()

    def wait(self, timeout_s: float) -> None:
        pass

    def close(self) -> None:
        pass


class Mount:
    """ArduSub's mount driver, the device and the driver on one virtual clock."""

    def __init__(self, tmp_path, rig: Rig | None = None) -> None:
        self.rig = rig or Rig().active()
        rig = self.rig
        self.link = MemoryLink()
        cfg = rig.cfg
        params = ParamStore(cfg.control, cfg.mavlink.status_rate_hz, tmp_path / "params.json", cfg.limits.tilt_max_deg)
        self.device = GimbalDevice(
            cfg,
            rig.mailbox,
            lambda: rig.outputs[-1].status if rig.outputs else None,
            rig.core.ws,
            params,
            lambda: None,
            lambda: None,
            EventLog("mavlink", io.StringIO()),
            link=self.link,
            clock=lambda: rig.now_ns,
        )
        self.ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mav.MAVLink(None)
        self.heading_rad = 0.0
        self.vehicle_state = True  # AUTOPILOT_STATE_FOR_GIMBAL_DEVICE with every update
        self.status = None  # the last GIMBAL_DEVICE_ATTITUDE_STATUS
        self.statuses = []  # every one, as ArduPilot's mount driver reads it: (ticks, roll, pitch, yaw, failure flags)
        self.reports: list = []  # every one with the faults of the tick it reported: (message, faults)
        self.texts: list[str] = []  # every STATUSTEXT
        self.ticks = 0

    def send(self, msg) -> None:
        self.link.inbox.append(bytes(msg.pack(self.ap)))

    def run(self, seconds: float, targets) -> None:
        """``targets``: the (flags, q, rates) of each update, or a function of the time since the start returning them."""
        start = self.ticks
        while self.ticks - start < round(seconds * self.rig.cfg.control.rate_hz):
            if (self.ticks - start) % UPDATE_TICKS == 0:
                t_s = (self.ticks - start) / self.rig.cfg.control.rate_hz
                q_vehicle = list(quaternion_from_euler(0.0, 0.0, self.heading_rad))
                if self.vehicle_state:
                    self.send(
                        self.ap.autopilot_state_for_gimbal_device_encode(1, 0, 0, q_vehicle, 0, 0.0, 0.0, 0.0, 0, NAN, 0, 0, 0.0)
                    )
                for flags, q, rates in targets(t_s) if callable(targets) else targets:
                    self.send(self.ap.gimbal_device_set_attitude_encode(*GIMBAL, flags, q, *rates))
                while not self.device.receive_batch():  # a cycle's input is bounded in host time: all at this tick
                    pass
            self.rig.tick()
            self.ticks += 1
            if self.ticks % STATUS_TICKS == 0:
                status = self.rig.outputs[-1].status
                self.device.attitude_out.status(status)
                self.device.text.update(status)
                for m in self.parser.parse_buffer(bytes(self.link.out)) or []:
                    if m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS" and m.target_system in (0, 1):  # routing
                        self.status = m
                        self.statuses.append((self.ticks, *euler_from_quaternion(tuple(m.q)), m.failure_flags))
                        self.reports.append((m, status.faults))
                    elif m.get_type() == "STATUSTEXT":
                        self.texts.append(m.text)
                self.link.out.clear()

    def reported(self) -> tuple[float, float]:
        """(pitch, yaw) in degrees as ArduPilot logs them: Euler ZYX, body-frame yaw."""
        _, pitch, yaw = euler_from_quaternion(tuple(self.status.q))
        return math.degrees(pitch), math.degrees(yaw)


def angle(pitch_deg, yaw_deg, flags=0):
    """Quaternion::from_euler (ZYX), rates NaN; flags 0 (body-frame yaw) or 28 (earth-frame yaw)."""
    return flags, list(quaternion_from_euler(0.0, math.radians(pitch_deg), math.radians(yaw_deg))), (NAN, NAN, NAN)


def rate(pitch_deg_s, yaw_deg_s):
    return 0, [NAN] * 4, (0.0, math.radians(pitch_deg_s), math.radians(yaw_deg_s))


RETRACT = (mav.GIMBAL_DEVICE_FLAGS_RETRACT, [NAN] * 4, (0.0, 0.0, 0.0))


@pytest.fixture
def mount(tmp_path):
    return Mount(tmp_path)


def test_every_targeting_mode_reports_its_target(mount, capsys):
    seen = []

    def at(pitch_deg, yaw_deg, what):
        seen.append((what, mount.reported(), (pitch_deg, yaw_deg)))

    mount.run(1.0, [rate(0.0, 0.0)])
    at(0.0, 0.0, "rate 0 holds neutral")
    mount.run(1.5, [angle(-10.0, 8.0)])
    at(-10.0, 8.0, "angle, body-frame yaw")
    assert mount.status.flags & mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
    # earth-frame yaw (flags 28) at a heading of 32.6°: 38.6° from North is 6° right of the nose
    mount.heading_rad = math.radians(32.6)
    mount.run(1.5, [angle(5.0, 38.6, EARTH_FRAME)])
    at(5.0, 6.0, "earth-frame yaw")
    mount.heading_rad = math.radians(-20.0)  # the vehicle turns: the thruster keeps pointing at 38.6° from North
    mount.run(1.5, [angle(5.0, -12.0, EARTH_FRAME)])
    at(5.0, 8.0, "earth-frame yaw after a turn")
    mount.run(1.5, [RETRACT, angle(0.0, 0.0)])  # RETRACT as 4.5/4.6 send it, with an angle-0 message each update
    at(0.0, 0.0, "retract (4.5)")
    mount.run(1.5, [angle(8.0, -6.0)])
    at(8.0, -6.0, "angle")
    mount.run(1.5, [RETRACT])  # master: the retract message only
    at(0.0, 0.0, "retract (master)")
    mount.run(1.5, [angle(-6.0, 4.0)])
    mount.run(1.5, [angle(0.0, 0.0)])  # NEUTRAL: MNT1_NEUTRAL_x (0, 0, 0) as an angle, flags 0
    at(0.0, 0.0, "neutral")
    off = [(w, tuple(round(g, 4) for g in got), want) for w, got, want in seen if math.dist(got, want) > TOLERANCE_DEG]
    with capsys.disabled():
        worst = max(math.dist(got, want) for _, got, want in seen)
        print(f"\n[report] ArduPilot's targeting modes in virtual time: worst reported attitude {worst:.4f}° off its target")
    assert off == []
    assert mount.status.failure_flags == 0
    assert dict(mount.rig.mailbox.counts().rejected) == {} and mount.device.counters["internal_errors"] == 0


@pytest.mark.parametrize(("axis", "sign", "hold_s"), [("pitch", 1.0, 0.4), ("yaw", -1.0, 0.3), ("pitch", -1.0, 0.2)])
def test_a_button_held_in_rate_mode_travels_30_deg_s_for_as_long_as_it_is_held(mount, axis, sign, hold_s, capsys):
    mount.run(1.0, [rate(0.0, 0.0)])
    pitch0, yaw0 = mount.reported()
    held = rate(sign * RC_RATE_DEG_S, 0.0) if axis == "pitch" else rate(0.0, sign * RC_RATE_DEG_S)
    mount.run(1.4, lambda t: [held] if t < hold_s - 1e-9 else [rate(0.0, 0.0)])
    pitch1, yaw1 = mount.reported()
    travel, other = (pitch1 - pitch0, yaw1 - yaw0) if axis == "pitch" else (yaw1 - yaw0, pitch1 - pitch0)
    commanded = sign * RC_RATE_DEG_S * hold_s
    with capsys.disabled():
        print(f"\n[report] rate mode, {axis} {sign * RC_RATE_DEG_S:+g}°/s for {hold_s} s: {travel:.4f}° ({commanded:g}° asked)")
    assert travel == pytest.approx(commanded, abs=0.01) and abs(other) < 0.02


CRITICAL = (  # ArduPilot's mount is "not healthy" with any of these, and refuses arming (ardupilot-mount-driver.md)
    mav.GIMBAL_DEVICE_ERROR_FLAGS_ENCODER_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_POWER_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
    | mav.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR
)


def test_delta_yaw_is_nan_until_the_heading_is_known_and_nothing_in_ardupilot_s_path_minds(mount):
    """common.xml: delta_yaw "NaN if unknown". Until AUTOPILOT_STATE_FOR_GIMBAL_DEVICE comes (ArduPilot streams it
    only once informed) the status carries NaN there; AP_Mount_Gremsy/MAVLink reads q (Euler ZYX, body-frame yaw),
    failure_flags and the arrival time only (ardupilot-mount-driver.md): its routing, health rule and attitude see
    the same status as with a heading, and body-frame targets are tracked as before."""
    mount.vehicle_state = False
    mount.run(1.0, [angle(0.0, 0.0)])
    mount.run(1.5, [angle(-7.0, 5.0)])
    unknown = mount.status
    reported_unknown = mount.reported()
    n_unknown = len(mount.statuses)
    mount.vehicle_state = True
    mount.heading_rad = math.radians(32.6)
    mount.run(1.5, [angle(-7.0, 5.0)])
    known = mount.status
    assert math.isnan(unknown.delta_yaw) and math.isnan(unknown.delta_yaw_velocity)
    assert known.delta_yaw == pytest.approx(math.radians(32.6), abs=1e-6) and known.delta_yaw_velocity == 0.0
    # ArduPilot's reading: every status routed to it, finite Euler angles, no critical flag, one at least every 1 s
    ticks = [t for t, *_ in mount.statuses]
    gaps_s = [(b - a) / mount.rig.cfg.control.rate_hz for a, b in itertools.pairwise(ticks)]
    assert n_unknown >= 20 and len(mount.statuses) >= n_unknown + 14
    assert all(math.isfinite(v) for _, r, p, y, _ in mount.statuses for v in (r, p, y))
    assert not any(flags & CRITICAL for *_, flags in mount.statuses) and max(gaps_s) <= 0.1 + 1e-9
    assert math.dist(reported_unknown, (-7.0, 5.0)) <= TOLERANCE_DEG
    assert math.dist(mount.reported(), reported_unknown) <= TOLERANCE_DEG  # the heading changes nothing it reads


def test_an_exception_caught_and_survived_is_counted_and_noted_for_the_supervisor(mount):
    """The worker's contract: the device survives a handler, a periodic job or a send that raised, counts it
    (``internal_errors``, ``send_errors``) and passes it to ``_note_error`` (its ``health()``)."""

    def broken(msg):
        raise ZeroDivisionError("a handler's bug")

    mount.device._handlers[mav.MAVLink_gimbal_device_set_attitude_message] = broken
    mount.send(mount.ap.gimbal_device_set_attitude_encode(*GIMBAL, *angle(1.0, 1.0)[:2], NAN, NAN, NAN))
    assert mount.device.receive_batch()
    assert mount.device._job("status", lambda: 1 / 0) is None

    def down():
        raise OSError("network is down")

    mount.device.backend.send(down)
    health = mount.device.health()
    assert mount.device.counters["internal_errors"] == 2 and mount.device.counters["send_errors"] == 1
    assert health.errors == 3 and health.error == "OSError: network is down"


@pytest.mark.parallel
@pytest.mark.parametrize("block", [False, True], ids=["report_only", "blocks_arming"])
def test_a_load_finding_is_reported_and_blocks_arming_only_when_configured(tmp_path, block):
    """Issue 25.4: the load monitor on, a rope caught while ArduSub sweeps the pitch; the finding is a STATUSTEXT and
    in the status, and the mount stays healthy (no critical flag) unless ``mavlink.load_findings_block_arming``."""
    from firmware_sim.plant import ExtraLoads
    from tests.support.response import duct_rig
    from tvc.faults import FaultKind

    rig = duct_rig(monitor=True, sim={"mismatch": {"force_noise_n": 2.0}}, mavlink={"load_findings_block_arming": block})
    m = Mount(tmp_path, rig.active())
    sweep = lambda t_s: [angle(10.0 * math.sin(2 * math.pi * 0.5 * t_s), 0.0)]  # noqa: E731
    m.run(6.0, sweep)
    assert m.reports and not any(faults for _, faults in m.reports)
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(30.0, -20.0)))
    m.run(3.0, lambda t_s: sweep(t_s + 6.0))
    found = [(msg, faults) for msg, faults in m.reports if any(f.kind == FaultKind.DUCT_FOULING for f in faults)]
    assert len(found) >= 10  # a second and more of 10 Hz statuses carried it
    assert any(t.startswith("TVC duct fouled") for t in m.texts), m.texts
    flags = {msg.failure_flags & CRITICAL for msg, _ in found}
    assert flags == ({mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR} if block else {0}), flags
    assert all((msg.failure_flags & CRITICAL) == 0 for msg, faults in m.reports if not faults)
