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

from tvc.mechanism.kinematics import DIRECTION_CONE_RAD, Kinematics
from tvc.mechanism.spatial import mat_t_vec, mat_vec, rotation_zyx


class GimbalMap:
    """``cone_rad``: how far off the base normal a requested thrust axis may point before it is turned back
    onto that cone on its own azimuth (the device passes a little more than its reachable set, so a request
    beyond reach keeps its direction into the workspace clamp; at most ``DIRECTION_CONE_RAD``)."""

    def __init__(self, mount_rpy_deg: tuple[float, float, float], cone_rad: float = DIRECTION_CONE_RAD) -> None:
        self.R = rotation_zyx(*(math.radians(a) for a in mount_rpy_deg))  # base → body
        self.cone_rad = cone_rad

    def tilt_for(self, pitch_rad: float, yaw_rad: float) -> tuple[float, float] | None:
        """(α, β) that points the thrust force along the device's (pitch, yaw), or, for a direction beyond
        ``cone_rad``, towards it as far as that cone; None when no tilt turns towards it (the force asked
        straight backwards, or non-finite angles)."""
        if not (math.isfinite(pitch_rad) and math.isfinite(yaw_rad)):
            return None
        force_body = (math.cos(pitch_rad) * math.cos(yaw_rad), math.cos(pitch_rad) * math.sin(yaw_rad), -math.sin(pitch_rad))
        n_base = mat_t_vec(self.R, (-force_body[0], -force_body[1], -force_body[2]))
        return Kinematics.tilt_toward(n_base, self.cone_rad)

    def attitude_for(self, alpha_rad: float, beta_rad: float) -> tuple[float, float]:
        """(pitch, yaw) of the thrust force for a tilt."""
        n_body = mat_vec(self.R, Kinematics.normal(alpha_rad, beta_rad))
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
