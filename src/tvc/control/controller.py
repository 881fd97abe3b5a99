"""The tilt controller, pure: inverse kinematics as feedforward plus a PID on the tilt error.

The error is the limited setpoint minus the tilt estimated by forward kinematics from the measured leg
lengths. The PID has its derivative on the measurement (low-pass filtered), an output limit, and
anti-windup by conditional integration with the integral clamped to the output limit. Its output is a
tilt correction; setpoint + correction is clamped into the reachable set and turned into leg lengths by
inverse kinematics. No kinematic leg target moves further than ``leg_speed_max`` allows in one tick; the load
feedforward's offsets (tvc.control.feedforward) are added after that limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvc.config import ControlConfig
from tvc.frozen import quick_init
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.workspace import Workspace


class AxisPid:
    def __init__(self, kp: float, ki: float, kd: float, limit: float, filter_hz: float) -> None:
        self.kp, self.ki, self.kd, self.limit = kp, ki, kd, limit
        self.tau_s = 1.0 / (2.0 * math.pi * filter_hz)
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.prev_measured: float | None = None
        self.d_filtered = 0.0

    def update(self, setpoint: float, measured: float, dt_s: float, integrate: bool = True) -> tuple[float, bool]:
        """(correction, saturated); ``integrate`` false: the integral is held."""
        err = setpoint - measured
        if self.prev_measured is not None and dt_s > 0:
            rate = (measured - self.prev_measured) / dt_s
            a = dt_s / (self.tau_s + dt_s)
            self.d_filtered += a * (rate - self.d_filtered)
        self.prev_measured = measured
        p, d = self.kp * err, -self.kd * self.d_filtered
        trial = self.integral + self.ki * err * dt_s
        out = p + trial + d
        if integrate and (abs(out) <= self.limit or (out > 0) != (err > 0)):
            self.integral = max(-self.limit, min(self.limit, trial))
        out = p + self.integral + d
        saturated = abs(out) > self.limit
        return max(-self.limit, min(self.limit, out)), saturated


@quick_init
@dataclass(frozen=True)
class ControlOutput:
    command_alpha_rad: float
    command_beta_rad: float
    correction_alpha_rad: float
    correction_beta_rad: float
    legs_mm: tuple[float, float, float]
    kinematic_mm: tuple[float, float, float]  # the step-limited inverse kinematics of the command, before any offset
    saturated: bool
    leg_step_limited: bool


class TiltController:
    def __init__(self, kin: Kinematics, ws: Workspace, cfg: ControlConfig) -> None:
        self.kin = kin
        self.ws = ws
        limit = math.radians(cfg.correction_max_deg)
        self.pid_alpha = AxisPid(cfg.kp, cfg.ki, cfg.kd, limit, cfg.derivative_filter_hz)
        self.pid_beta = AxisPid(cfg.kp, cfg.ki, cfg.kd, limit, cfg.derivative_filter_hz)
        self.leg_speed_max_mm_s = cfg.leg_speed_max_mm_s
        self.last_legs_mm: tuple[float, float, float] | None = None

    def reset(self, measured_legs_mm: tuple[float, float, float]) -> None:
        """Restart from the measured lengths: no integral, no stale target."""
        self.pid_alpha.reset()
        self.pid_beta.reset()
        self.last_legs_mm = measured_legs_mm

    def update(
        self,
        sp_alpha: float,
        sp_beta: float,
        est_alpha: float,
        est_beta: float,
        dt_s: float,
        offsets_mm: tuple[float, float, float] | None = None,
        integrate: bool = True,
    ) -> ControlOutput:
        """``offsets_mm``: the load feedforward's, added after the step limit (which bounds the kinematic targets:
        the offsets are forces in the firmware's units, and carry a change of load at once). ``integrate`` false:
        the PID's integrals are held."""
        ca, sat_a = self.pid_alpha.update(sp_alpha, est_alpha, dt_s, integrate)
        cb, sat_b = self.pid_beta.update(sp_beta, est_beta, dt_s, integrate)
        cmd = self.ws.clamp(sp_alpha + ca, sp_beta + cb)
        legs = self.kin.legs(cmd.alpha_rad, cmd.beta_rad)
        limited = False
        last = self.last_legs_mm
        if last is not None:
            step = self.leg_speed_max_mm_s * dt_s
            d0, d1, d2 = legs[0] - last[0], legs[1] - last[1], legs[2] - last[2]
            m0, m1, m2 = max(-step, min(step, d0)), max(-step, min(step, d1)), max(-step, min(step, d2))
            limited = abs(m0 - d0) > 1e-9 or abs(m1 - d1) > 1e-9 or abs(m2 - d2) > 1e-9
            legs = (last[0] + m0, last[1] + m1, last[2] + m2)
        self.last_legs_mm = kinematic = legs
        if offsets_mm is not None:
            legs = (legs[0] + offsets_mm[0], legs[1] + offsets_mm[1], legs[2] + offsets_mm[2])
        return ControlOutput(cmd.alpha_rad, cmd.beta_rad, ca, cb, legs, kinematic, sat_a or sat_b or cmd.clamped, limited)

    def hold(self, legs_mm: tuple[float, float, float]) -> None:
        """Targets set elsewhere (hold, stop): remember them so the next tick does not step."""
        self.last_legs_mm = legs_mm
