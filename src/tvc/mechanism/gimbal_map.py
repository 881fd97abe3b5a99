"""Gimbal attitude ↔ thruster tilt, pure: the mounting, quaternions, and the limits to advertise.

The device's attitude is the direction of the force the thruster puts on the vehicle, in the vehicle
body frame (FRD: x forward, y right, z down): neutral (pitch = yaw = 0) pushes straight forward, pitch up
turns the force upwards, yaw right turns it to the right. The platform normal n (the propeller axis,
pointing aft) is minus that direction. ``mount_rpy_deg`` is the base frame's orientation in the body
frame (Z-Y-X Euler); the default [0, -90, 0] puts base z aft, base x down and base y right, so that
yaw ≈ α and pitch ≈ β for small angles.
"""

from __future__ import annotations

import math

from tvc.mechanism.kinematics import DIRECTION_CONE_RAD, Kinematics, Vec3

Mat = tuple[Vec3, Vec3, Vec3]


def rotation_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll): columns are the rotated frame's axes in the reference frame."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll_rad),
        math.sin(roll_rad),
        math.cos(pitch_rad),
        math.sin(pitch_rad),
        math.cos(yaw_rad),
        math.sin(yaw_rad),
    )
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def _mul(R: Mat, v: Vec3) -> Vec3:
    return (
        R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
        R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
        R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2],
    )


def _mul_t(R: Mat, v: Vec3) -> Vec3:
    return (
        R[0][0] * v[0] + R[1][0] * v[1] + R[2][0] * v[2],
        R[0][1] * v[0] + R[1][1] * v[1] + R[2][1] * v[2],
        R[0][2] * v[0] + R[1][2] * v[1] + R[2][2] * v[2],
    )


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of Rz(yaw)·Ry(pitch)·Rx(roll), MAVLink's order."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def euler_from_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a unit quaternion (w, x, y, z), Z-Y-X."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class GimbalMap:
    """``cone_rad``: how far off the base normal a requested thrust axis may point before it is turned back
    onto that cone on its own azimuth (the device passes a little more than its reachable set, so a request
    beyond reach keeps its direction into the workspace clamp; at most ``DIRECTION_CONE_RAD``)."""

    def __init__(self, mount_rpy_deg: tuple[float, float, float], cone_rad: float = DIRECTION_CONE_RAD) -> None:
        self.R = rotation_rpy(*(math.radians(a) for a in mount_rpy_deg))  # base → body
        self.cone_rad = cone_rad

    def tilt_for(self, pitch_rad: float, yaw_rad: float) -> tuple[float, float] | None:
        """(α, β) that points the thrust force along the device's (pitch, yaw), or, for a direction beyond
        ``cone_rad``, towards it as far as that cone; None when no tilt turns towards it (the force asked
        straight backwards, or non-finite angles)."""
        if not (math.isfinite(pitch_rad) and math.isfinite(yaw_rad)):
            return None
        force_body = (math.cos(pitch_rad) * math.cos(yaw_rad), math.cos(pitch_rad) * math.sin(yaw_rad), -math.sin(pitch_rad))
        n_base = _mul_t(self.R, (-force_body[0], -force_body[1], -force_body[2]))
        return Kinematics.tilt_toward(n_base, self.cone_rad)

    def attitude_for(self, alpha_rad: float, beta_rad: float) -> tuple[float, float]:
        """(pitch, yaw) of the thrust force for a tilt."""
        n_body = _mul(self.R, Kinematics.normal(alpha_rad, beta_rad))
        f = (-n_body[0], -n_body[1], -n_body[2])
        return math.asin(max(-1.0, min(1.0, -f[2]))), math.atan2(f[1], f[0])

    def rates_for(
        self, alpha_rad: float, beta_rad: float, pitch_rate: float, yaw_rate: float, dt: float = 1e-3
    ) -> tuple[float, float] | None:
        """(α̇, β̇) for device rates at the current tilt (by a small step through the map); None where the
        map has no tilt for the step (see ``tilt_for``)."""
        p, y = self.attitude_for(alpha_rad, beta_rad)
        step = self.tilt_for(p + pitch_rate * dt, y + yaw_rate * dt)
        if step is None:
            return None
        return (step[0] - alpha_rad) / dt, (step[1] - beta_rad) / dt
