"""The reachable tilt set, pure.

A tilt is a point (α, β) of the tilt plane; its direction is φ = atan2(β, α) and its size ρ = |(α, β)|.
The reachable set is every tilt whose pose keeps each leg inside its stroke, each joint inside its
angle limits and the thrust axis inside the tilt cone. It is star-shaped around (0, 0) and not a
circle. ``Workspace`` tabulates its boundary ρ_max(φ) once; ``clamp`` scales a requested tilt back
along its own direction and checks the result exactly, so it never leaves the set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvc.config import LimitsConfig
from tvc.kinematics import Kinematics, limit_violations

_RHO_CAP_RAD = math.radians(60.0)


@dataclass(frozen=True)
class Clamped:
    alpha_rad: float
    beta_rad: float
    clamped: bool
    scale: float  # 1.0 when the request was inside


class Workspace:
    def __init__(self, kin: Kinematics, limits: LimitsConfig, h_mm: float | None = None, directions: int = 720) -> None:
        self.kin = kin
        self.limits = limits
        self.h_mm = kin.h_mm if h_mm is None else h_mm
        if limit_violations(kin, limits, kin.inverse(0.0, 0.0, self.h_mm)):
            raise ValueError("the home pose itself is outside the limits")
        self._n = directions
        self._phi_step = 2.0 * math.pi / directions
        self._rho = [self.max_tilt_exact(k * self._phi_step) for k in range(directions)]

    def feasible(self, alpha_rad: float, beta_rad: float) -> bool:
        return not limit_violations(self.kin, self.limits, self.kin.inverse(alpha_rad, beta_rad, self.h_mm))

    def binding_limits(self, phi_rad: float) -> tuple[str, ...]:
        """What stops the tilt in direction φ: the violations just beyond the boundary."""
        rho = self.max_tilt_exact(phi_rad) * (1.0 + 1e-6) + 1e-9
        pose = self.kin.inverse(rho * math.cos(phi_rad), rho * math.sin(phi_rad), self.h_mm)
        return limit_violations(self.kin, self.limits, pose)

    def max_tilt_exact(self, phi_rad: float, tol_rad: float = 1e-10) -> float:
        """Largest ρ such that ρ·(cos φ, sin φ) is reachable, by bisection."""
        c, s = math.cos(phi_rad), math.sin(phi_rad)
        return self._bisect(c, s, 0.0, _RHO_CAP_RAD, tol_rad)

    def _bisect(self, c: float, s: float, lo: float, hi: float, tol_rad: float) -> float:
        if self.feasible(hi * c, hi * s):
            return hi
        while hi - lo > tol_rad:
            mid = 0.5 * (lo + hi)
            if self.feasible(mid * c, mid * s):
                lo = mid
            else:
                hi = mid
        return lo

    def max_tilt(self, phi_rad: float) -> float:
        """ρ_max(φ) interpolated from the table (fast; may exceed the exact value near corners)."""
        x = (phi_rad % (2.0 * math.pi)) / self._phi_step
        k = int(x)
        f = x - k
        return (1.0 - f) * self._rho[k % self._n] + f * self._rho[(k + 1) % self._n]

    def boundary(self) -> list[tuple[float, float]]:
        """(φ, ρ_max) for every tabulated direction, rad."""
        return [(k * self._phi_step, r) for k, r in enumerate(self._rho)]

    def clamp(self, alpha_rad: float, beta_rad: float) -> Clamped:
        """The requested tilt if reachable, else the reachable tilt on its own ray nearest to it."""
        rho = math.hypot(alpha_rad, beta_rad)
        if rho == 0.0:
            return Clamped(0.0, 0.0, False, 1.0)
        phi = math.atan2(beta_rad, alpha_rad)
        rmax = self.max_tilt(phi)
        if rho <= rmax and self.feasible(alpha_rad, beta_rad):
            return Clamped(alpha_rad, beta_rad, False, 1.0)
        c, s = alpha_rad / rho, beta_rad / rho
        target = min(rho, rmax)
        if not self.feasible(target * c, target * s):
            target = self._bisect(c, s, 0.0, target, 1e-10)
        scale = target / rho
        return Clamped(target * c, target * s, True, scale)
