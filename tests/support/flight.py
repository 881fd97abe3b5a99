"""A rig flown the way the vcan tests' autopilot flies `tvc run`: (pitch°, yaw°) through the gimbal map, in virtual time."""

from __future__ import annotations

import math
from collections.abc import Callable

from tests.support.rig import Rig
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.mechanism.gimbal_map import GimbalMap

Motion = Callable[[float], tuple[float, float]]  # time s → (pitch°, yaw°) asked over MAVLink


def hold(pitch_deg: float, yaw_deg: float) -> Motion:
    return lambda t: (pitch_deg, yaw_deg)


def yaw_sine(amplitude_deg: float) -> Motion:
    return lambda t: (0.0, amplitude_deg * math.sin(t))


def circle(radius_deg: float) -> Motion:
    return lambda t: (radius_deg * math.cos(t), radius_deg * math.sin(t))


class Flight:
    """A rig flown by MAVLink-like (pitch°, yaw°) setpoints through the gimbal map, as `tvc run` turns them."""

    def __init__(self, **control) -> None:
        self.rig = Rig(control={"fault_retries": 20, **control}).active()
        self.map = GimbalMap(self.rig.cfg.mavlink.mount_rpy_deg, self.rig.core.ws.reach_rad() + math.radians(1.0))
        self.t_s = 0.0

    def setpoint(self, motion: Motion) -> Setpoint:
        pitch, yaw = motion(self.t_s)
        tilt = self.map.tilt_for(math.radians(pitch), math.radians(yaw))
        assert tilt is not None
        return Setpoint(SetpointMode.ANGLE, self.rig.now_ns, "test", *tilt)

    def tick(self, motion: Motion):
        out = self.rig.tick(self.setpoint(motion))
        self.t_s += self.rig.period_ns / 1e9
        return out

    def fly(self, seconds: float, motion: Motion, until=None) -> list:
        outs = []
        for _ in range(round(seconds * self.rig.cfg.control.rate_hz)):
            outs.append(self.tick(motion))
            if until is not None and until(outs[-1]):
                break
        return outs
