"""ArduPilot's mount driver against the gimbal device and the driver in virtual time: the product's own message
handling (``GimbalDevice``, its gimbal map, its attitude status) on an in-memory link, the rig's control core and
simulator at 200 Hz, ArduPilot's 50 Hz update as tests/integration/test_ardupilot_driver.py plays it over UDP.

What the real-time test can only bound on a host's clock is judged here exactly: the reported attitudes of every
targeting mode (angle, body- and earth-frame yaw, retract as 4.5/4.6 and master send it, neutral) and the travel
of ArduSub's 30 °/s buttons in rate mode.
"""

from __future__ import annotations

import io
import math
from collections import Counter, deque
from contextlib import nullcontext
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.support.rig import Rig
from tvc.control.params import ParamStore
from tvc.io import mavlink_device
from tvc.io.log import EventLog
from tvc.io.mavlink_device import GimbalDevice
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

NAN = math.nan
GIMBAL = (1, 154)
EARTH_FRAME = mav.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mav.GIMBAL_DEVICE_FLAGS_PITCH_LOCK | mav.GIMBAL_DEVICE_FLAGS_YAW_LOCK
RC_RATE_DEG_S = 30.0  # MNT1_RC_RATE: ArduSub's tilt/pan buttons
UPDATE_TICKS = 4  # ArduPilot's 50 Hz mount update at the loop's 200 Hz
STATUS_TICKS = 20  # the device's 10 Hz attitude status
TOLERANCE_DEG = 0.02  # the reported attitude against the target, 1.5 s after it was sent


class MemoryLink:
    """The device's link (``mavlink_device._Link``) in memory: datagrams in, everything written out."""

    datagrams = True

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()
        self.inbox: deque[bytes] = deque()
        self.out = bytearray()

    def receive(self):
        return (self.inbox.popleft(), ("127.0.0.1", 14550)) if self.inbox else None

    def heard(self, addr) -> None:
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

    def __init__(self, monkeypatch, tmp_path, rig: Rig | None = None) -> None:
        self.rig = rig or Rig().active()
        rig = self.rig
        self.link = MemoryLink()
        clock = SimpleNamespace(monotonic_ns=lambda: rig.now_ns, monotonic=lambda: rig.now_ns / 1e9, time=lambda: 1.8e9)
        monkeypatch.setattr(mavlink_device, "time", clock)
        monkeypatch.setattr(mavlink_device, "_open_link", lambda *args: self.link)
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
        )
        self.ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mav.MAVLink(None)
        self.heading_rad = 0.0
        self.status = None  # the last GIMBAL_DEVICE_ATTITUDE_STATUS
        self.statuses: list = []  # every one, with the faults of the tick it reported: (message, faults)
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
                self.send(
                    self.ap.autopilot_state_for_gimbal_device_encode(1, 0, 0, q_vehicle, 0, 0.0, 0.0, 0.0, 0, NAN, 0, 0, 0.0)
                )
                for flags, q, rates in targets(t_s) if callable(targets) else targets:
                    self.send(self.ap.gimbal_device_set_attitude_encode(*GIMBAL, flags, q, *rates))
                while self.device._receive_one():
                    pass
            self.rig.tick()
            self.ticks += 1
            if self.ticks % STATUS_TICKS == 0:
                status = self.rig.outputs[-1].status
                self.device._attitude_status(status)
                self.device._fault_text(status)
                for m in self.parser.parse_buffer(bytes(self.link.out)) or []:
                    if m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                        self.status = m
                        self.statuses.append((m, status.faults))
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
def mount(monkeypatch, tmp_path):
    return Mount(monkeypatch, tmp_path)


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


@pytest.mark.parallel
@pytest.mark.parametrize("block", [False, True], ids=["report_only", "blocks_arming"])
def test_a_load_finding_is_reported_and_blocks_arming_only_when_configured(monkeypatch, tmp_path, block):
    """Issue 25.4: the load monitor on, a rope caught while ArduSub sweeps the pitch; the finding is a STATUSTEXT and
    in the status, and the mount stays healthy (no critical flag) unless ``mavlink.load_findings_block_arming``."""
    from firmware_sim.plant import ExtraLoads
    from tests.support.response import duct_rig
    from tvc.faults import FaultKind

    rig = duct_rig(monitor=True, sim={"mismatch": {"force_noise_n": 2.0}}, mavlink={"load_findings_block_arming": block})
    m = Mount(monkeypatch, tmp_path, rig.active())
    sweep = lambda t_s: [angle(10.0 * math.sin(2 * math.pi * 0.5 * t_s), 0.0)]  # noqa: E731
    m.run(6.0, sweep)
    assert m.statuses and not any(faults for _, faults in m.statuses)
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(30.0, -20.0)))
    m.run(3.0, lambda t_s: sweep(t_s + 6.0))
    found = [(msg, faults) for msg, faults in m.statuses if any(f.kind == FaultKind.DUCT_FOULING for f in faults)]
    assert len(found) >= 10  # a second and more of 10 Hz statuses carried it
    assert any(t.startswith("TVC duct fouled") for t in m.texts), m.texts
    flags = {msg.failure_flags & CRITICAL for msg, _ in found}
    assert flags == ({mav.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR} if block else {0}), flags
    assert all((msg.failure_flags & CRITICAL) == 0 for msg, faults in m.statuses if not faults)
