"""Vectors, 3×3 matrices, rotations and quaternions in plain floats, pure.

Plain tuples, not numpy: at this size numpy's per-call cost is larger than the arithmetic, and the control
tick and the simulator call these thousands of times a second. Angles in radians; a rotation
``rotation_zyx(x, y, z) = Rz(z)·Ry(y)·Rx(x)`` (Z-Y-X Euler: the platform's (α, β, γ), the vehicle's
(roll, pitch, yaw)); its columns are the rotated frame's axes in the reference frame. Quaternions are
(w, x, y, z), MAVLink's order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
Quaternion = tuple[float, float, float, float]


def all_finite(*values: object) -> bool:
    """Every value a real number (int or float, not bool-like strings) and finite."""
    for v in values:  # noqa: SIM110 (a loop, not all(<generator>): IK calls this every time, the generator costs 0.4 µs)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            return False
    return True


def rotation_zyx(x_rad: float, y_rad: float, z_rad: float) -> Mat3:
    """Rz(z)·Ry(y)·Rx(x)."""
    cx, sx = math.cos(x_rad), math.sin(x_rad)
    cy, sy = math.cos(y_rad), math.sin(y_rad)
    cz, sz = math.cos(z_rad), math.sin(z_rad)
    return (
        (cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx),
        (sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx),
        (-sy, cy * sx, cy * cx),
    )


def mat_vec(R: Mat3, v: Sequence[float]) -> Vec3:
    """R·v."""
    return (
        R[0][0] * v[0] + R[0][1] * v[1] + R[0][2] * v[2],
        R[1][0] * v[0] + R[1][1] * v[1] + R[1][2] * v[2],
        R[2][0] * v[0] + R[2][1] * v[1] + R[2][2] * v[2],
    )


def mat_t_vec(R: Mat3, v: Sequence[float]) -> Vec3:
    """Rᵀ·v."""
    return (
        R[0][0] * v[0] + R[1][0] * v[1] + R[2][0] * v[2],
        R[0][1] * v[0] + R[1][1] * v[1] + R[2][1] * v[2],
        R[0][2] * v[0] + R[1][2] * v[1] + R[2][2] * v[2],
    )


def mat_mul(A: Mat3, B: Mat3) -> Mat3:
    """A·B."""
    r0, r1, r2 = (
        (
            A[i][0] * B[0][0] + A[i][1] * B[1][0] + A[i][2] * B[2][0],
            A[i][0] * B[0][1] + A[i][1] * B[1][1] + A[i][2] * B[2][1],
            A[i][0] * B[0][2] + A[i][1] * B[1][2] + A[i][2] * B[2][2],
        )
        for i in range(3)
    )
    return r0, r1, r2


def transpose(A: Mat3) -> Mat3:
    return (A[0][0], A[1][0], A[2][0]), (A[0][1], A[1][1], A[2][1]), (A[0][2], A[1][2], A[2][2])


def solve3(J: tuple[Vec3, Vec3, Vec3], f: Vec3) -> Vec3 | None:
    """J·x = f by Cramer's rule; None when J is singular."""
    (a, b, c), (d, e, g), (h, i, k) = J
    det = a * (e * k - g * i) - b * (d * k - g * h) + c * (d * i - e * h)
    if abs(det) < 1e-300:
        return None
    x0 = (f[0] * (e * k - g * i) - b * (f[1] * k - g * f[2]) + c * (f[1] * i - e * f[2])) / det
    x1 = (a * (f[1] * k - g * f[2]) - f[0] * (d * k - g * h) + c * (d * f[2] - f[1] * h)) / det
    x2 = (a * (e * f[2] - f[1] * i) - b * (d * f[2] - f[1] * h) + f[0] * (d * i - e * h)) / det
    return (x0, x1, x2)


def inverse3(A: Mat3) -> Mat3:
    """3×3 inverse by the adjugate (the plant's matrices are well conditioned: M and K are positive definite,
    J_L is regular everywhere in the workspace)."""
    (a, b, c), (d, e, f), (g, h, i) = A
    co = (e * i - f * h, f * g - d * i, d * h - e * g)
    det = a * co[0] + b * co[1] + c * co[2]
    if det == 0.0:
        raise ZeroDivisionError("singular 3x3 matrix")
    r = 1.0 / det
    return (
        (co[0] * r, (c * h - b * i) * r, (b * f - c * e) * r),
        (co[1] * r, (a * i - c * g) * r, (c * d - a * f) * r),
        (co[2] * r, (b * g - a * h) * r, (a * e - b * d) * r),
    )


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> Quaternion:
    """(w, x, y, z) of Rz(yaw)·Ry(pitch)·Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def euler_from_quaternion(q: Quaternion) -> Vec3:
    """(roll, pitch, yaw) of a unit quaternion (w, x, y, z), Z-Y-X."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_from_matrix(R: Mat3) -> Quaternion:
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = R[0][0] + R[1][1] + R[2][2]
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        return 0.25 * s, (R[2][1] - R[1][2]) / s, (R[0][2] - R[2][0]) / s, (R[1][0] - R[0][1]) / s
    if R[0][0] > R[1][1] and R[0][0] > R[2][2]:
        s = math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]) * 2
        return (R[2][1] - R[1][2]) / s, 0.25 * s, (R[0][1] + R[1][0]) / s, (R[0][2] + R[2][0]) / s
    if R[1][1] > R[2][2]:
        s = math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]) * 2
        return (R[0][2] - R[2][0]) / s, (R[0][1] + R[1][0]) / s, 0.25 * s, (R[1][2] + R[2][1]) / s
    s = math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]) * 2
    return (R[1][0] - R[0][1]) / s, (R[0][2] + R[2][0]) / s, (R[1][2] + R[2][1]) / s, 0.25 * s
