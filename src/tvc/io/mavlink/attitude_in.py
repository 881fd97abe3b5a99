"""The gimbal's attitude in: GIMBAL_DEVICE_SET_ATTITUDE to the setpoint mailbox, and the vehicle's heading from
AUTOPILOT_STATE_FOR_GIMBAL_DEVICE.

Angle mode (unit q, rates NaN) → an angle setpoint (any direction: beyond the reachable set it is turned back on
its own azimuth); rate mode (q NaN, pitch/yaw rates) → a rate setpoint; RETRACT or NEUTRAL → neutral. An
earth-frame yaw (YAW_IN_EARTH_FRAME, or YAW_LOCK without a frame flag, as ArduPilot sends it) is turned into a
vehicle-frame yaw with the heading, and refused while that is stale. Every refusal is counted in the mailbox.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

from tvc.control.setpoint import MAX_RATE_RADS, Setpoint, SetpointMode
from tvc.control.status import TickStatus
from tvc.io.mailbox import SetpointMailbox
from tvc.io.mavlink.backend import Backend, finite
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.spatial import euler_from_quaternion

FLAG_RETRACT: int = mavlink2.GIMBAL_DEVICE_FLAGS_RETRACT
FLAG_NEUTRAL: int = mavlink2.GIMBAL_DEVICE_FLAGS_NEUTRAL
FLAG_YAW_LOCK: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_LOCK
FLAG_YAW_IN_VEHICLE_FRAME: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
FLAG_YAW_IN_EARTH_FRAME: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
VEHICLE_ATTITUDE_MAX_AGE_S = 0.5  # AUTOPILOT_STATE_FOR_GIMBAL_DEVICE comes at 50 Hz: older than this is stale
UNIT_TOLERANCE = 1e-3


def _unit(q: tuple[float, ...]) -> tuple[float, float, float, float] | None:
    """``q`` normalised, or None when it is not finite or not a unit quaternion within ``UNIT_TOLERANCE``."""
    norm = math.sqrt(sum(v * v for v in q)) if finite(*q) else math.nan
    if not abs(norm - 1.0) <= UNIT_TOLERANCE:
        return None
    return q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm


class VehicleState:
    """The vehicle's heading and yaw rate, from AUTOPILOT_STATE_FOR_GIMBAL_DEVICE of the vehicle's own system."""

    def __init__(self, backend: Backend) -> None:
        self.b = backend
        self.yaw_rad = math.nan
        self.yaw_rate_rads = 0.0
        self._at_ns: int | None = None

    def fresh(self, now_ns: int) -> bool:
        return self._at_ns is not None and now_ns - self._at_ns <= VEHICLE_ATTITUDE_MAX_AGE_S * 1e9

    def handle(self, msg: mavlink2.MAVLink_autopilot_state_for_gimbal_device_message) -> None:
        if not self.b.for_me(msg):
            return
        if msg.get_srcSystem() != self.b.mcfg.system_id:
            self.b.counters["vehicle_state_other_system"] += 1
            return
        q = _unit(tuple(float(v) for v in msg.q))
        if q is None:
            self.b.counters["vehicle_state_invalid"] += 1
            return
        self.yaw_rad = euler_from_quaternion(q)[2]
        rate = float(msg.angular_velocity_z)
        self.yaw_rate_rads = rate if finite(rate) else 0.0
        self._at_ns = self.b.clock()
        self.b.counters["vehicle_state"] += 1


class AttitudeIn:
    def __init__(
        self,
        backend: Backend,
        mailbox: SetpointMailbox,
        gimbal_map: GimbalMap,
        vehicle: VehicleState,
        status: Callable[[], TickStatus | None],
        on_earth_frame_refused: Callable[[int], None],
    ) -> None:
        self.b = backend
        self.mailbox = mailbox
        self.map = gimbal_map
        self.vehicle = vehicle
        self.status = status
        self.on_earth_frame_refused = on_earth_frame_refused

    def _refuse(self, reason: str) -> None:
        """A setpoint refused before the mailbox: counted there (``rejected.setpoints``), logged rate-limited."""
        self.mailbox.reject(reason)
        self.b.log.limited(reason, "mavlink_setpoint_refused", interval_s=self.b.refusal_log_interval_s)

    def _put(self, sp: Setpoint) -> None:
        if not self.mailbox.put(sp):  # the mailbox's own validation refused it (and counted it)
            self.b.log.limited(
                f"{sp.origin}_invalid", "mavlink_setpoint_refused", interval_s=self.b.refusal_log_interval_s, mode=sp.mode.value
            )

    def handle(self, msg: mavlink2.MAVLink_gimbal_device_set_attitude_message) -> None:
        if not self.b.for_me(msg):
            return
        now = self.b.clock()
        flags = int(msg.flags)
        if flags & (FLAG_RETRACT | FLAG_NEUTRAL):
            self._put(Setpoint(SetpointMode.NEUTRAL, now, "mavlink"))
            return
        # yaw relative to North: YAW_IN_EARTH_FRAME, or (as ArduPilot marks it) YAW_LOCK without a frame flag
        earth = bool(flags & FLAG_YAW_IN_EARTH_FRAME) or (
            bool(flags & FLAG_YAW_LOCK) and not flags & (FLAG_YAW_IN_VEHICLE_FRAME | FLAG_YAW_IN_EARTH_FRAME)
        )
        if earth and not self.vehicle.fresh(now):
            self._refuse("mavlink_earth_frame_no_vehicle_attitude")
            self.on_earth_frame_refused(now)
            return
        q_raw = tuple(float(v) for v in msg.q)
        rates = (float(msg.angular_velocity_x), float(msg.angular_velocity_y), float(msg.angular_velocity_z))
        if finite(*q_raw):
            q = _unit(q_raw)
            if q is None:
                self._refuse("mavlink_not_unit_quaternion")
                return
            _, pitch, yaw = euler_from_quaternion(q)
            if earth:
                yaw = math.remainder(yaw - self.vehicle.yaw_rad, math.tau)
            # any direction: beyond the reachable set it is turned back on its own azimuth (the loop's clamp
            # then takes it to the boundary); only a force asked straight backwards has no direction to turn to
            tilt = self.map.tilt_for(pitch, yaw)
            if tilt is None:
                self._refuse("mavlink_no_thrust_direction")
                return
            self._put(Setpoint(SetpointMode.ANGLE, now, "mavlink", tilt[0], tilt[1]))
        elif all(math.isnan(v) for v in q_raw) and finite(rates[1], rates[2]):
            yaw_rate = rates[2] - self.vehicle.yaw_rate_rads if earth else rates[2]
            if max(abs(rates[1]), abs(yaw_rate)) > MAX_RATE_RADS:
                self._refuse("mavlink_rate_out_of_range")
                return
            status = self.status()
            lim = None if status is None else status.limited
            a0, b0 = (0.0, 0.0) if lim is None else (math.radians(lim.alpha_deg), math.radians(lim.beta_deg))
            step = self.map.rates_for(a0, b0, rates[1], yaw_rate)
            if step is None:
                self._refuse("mavlink_no_thrust_direction")
                return
            self._put(Setpoint(SetpointMode.RATE, now, "mavlink", alpha_rate_rads=step[0], beta_rate_rads=step[1]))
        else:
            self._refuse("mavlink_no_valid_attitude")
