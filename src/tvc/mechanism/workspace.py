"""The reachable tilt set, pure.

A tilt is a point (α, β) of the tilt plane; its direction is φ = atan2(β, α) and its size ρ = |(α, β)|.
The reachable set is every tilt whose pose keeps each leg inside its stroke, each joint inside its
angle limits and the thrust axis inside the tilt cone. It is star-shaped around (0, 0) and not a
circle. ``Workspace`` tabulates its boundary ρ_max(φ) once; ``clamp`` scales a requested tilt back
along its own direction and checks the result exactly, so it never leaves the set. Where the table
overshoots (it interpolates across the corners of the set) the boundary on the ray is the root of the
continuous ``limit_margin``, found by the Illinois method in a few evaluations.

Most requests lie well inside. Each sector between two tabulated directions also keeps an inner radius,
``_INNER`` of the smaller of its two ends, checked exactly on the sector's middle ray when the table is
built; a tilt closer to neutral than its sector's inner radius is reachable without evaluating the limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import acos, atan2, cos, inf, sin, sqrt

from tvc.config import LimitsConfig
from tvc.frozen import quick_init
from tvc.mechanism.kinematics import Kinematics, _finite, limit_violations

_RHO_CAP_RAD = math.radians(60.0)
_TOL_RAD = 1e-10
_ILLINOIS_STEPS = 40  # it needs 3-10; bisection after that
_RECENT = 4  # clamps remembered (``Workspace.clamp``)
_BRACKET = 0.9  # the root search on a ray starts from this fraction of the table's radius when it is reachable
_DEG = 180.0 / math.pi  # what math.degrees multiplies by
_TWO_PI = 2.0 * math.pi
_INNER = 0.99  # a sector's inner radius, as a fraction of the smaller of its ends' (see the module's docstring)


@quick_init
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
        # ``margin``'s constants: the legs' joints (c_i, b_i, u_i) and the limits, as plain floats
        self._legs = tuple((c[0], c[1], b[0], b[1], b[2], u[0], u[1]) for c, b, u in zip(kin.c_mm, kin.b_mm, kin.u))
        self._limits = (
            limits.stroke_min_mm,
            limits.stroke_max_mm,
            limits.revolute_min_deg,
            limits.revolute_max_deg,
            limits.spherical_max_deg,
            limits.tilt_max_deg,
        )
        self._n = directions
        self._phi_step = 2.0 * math.pi / directions
        self._rho = [self.max_tilt_exact(k * self._phi_step) for k in range(directions)]
        self._inner = [self._inner_radius(k) for k in range(directions)]
        self._recent: dict[tuple[float, float], Clamped] = {}  # the last few clamps (see ``clamp``)

    def _inner_radius(self, k: int) -> float:
        """Sector k's inner radius; 0 (no shortcut) when the middle ray's exact check refutes it."""
        r = _INNER * min(self._rho[k], self._rho[(k + 1) % self._n])
        phi = (k + 0.5) * self._phi_step
        return r if self.margin(r * math.cos(phi), r * math.sin(phi)) >= 0.0 else 0.0

    def _position(self, phi_rad: float) -> tuple[int, float]:
        """φ's place in the table: its sector k (the directions k and k + 1, modulo the table) and how far along it."""
        x = (phi_rad % _TWO_PI) / self._phi_step
        k = int(x)
        return k, x - k

    def inner_tilt(self, phi_rad: float) -> float:
        """The inner radius of φ's sector: every tilt closer to neutral on that sector is reachable."""
        return self._inner[self._position(phi_rad)[0] % self._n]

    def margin(self, alpha_rad: float, beta_rad: float) -> float:
        """``limit_margin`` of the tilt's pose at the workspace's height, bit for bit, without building the pose
        or its joint angles (the clamps evaluate it several times a tick)."""
        _finite("alpha, beta and h", alpha_rad, beta_rad, self.h_mm)
        return self._margin(alpha_rad, beta_rad)

    def _margin(self, alpha_rad: float, beta_rad: float) -> float:
        """``margin`` of a finite tilt (the clamp checks its request once; its evaluations are finite): the same
        arithmetic as ``limit_margin`` in one function, ``rotation_zyx``, ``parasitic_gamma`` and ``tilt_angle_rad``
        written out (their sines and cosines taken once), the clip to [-1, 1] and ``math.degrees`` as the
        comparisons and the product they make."""
        h = self.h_mm
        cx, sx, cy, sy = cos(alpha_rad), sin(alpha_rad), cos(beta_rad), sin(beta_rad)
        gamma = atan2(sx * sy, cx + cy)  # parasitic_gamma
        cz, sz = cos(gamma), sin(gamma)
        r00, r01, r02 = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx  # rotation_zyx(α, β, γ)
        r10, r11, r12 = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
        r20, r21, r22 = -sy, cy * sx, cy * cx
        r2 = self.kin.r2_mm
        px, py = r2 * r01, 0.5 * r2 * (r00 - r11)
        s_min, s_max, rev_min, rev_max, sph_max, tilt_max = self._limits
        m = inf
        for c0, c1, b0, b1, b2, u0, u1 in self._legs:
            s0 = px + r00 * c0 + r01 * c1 - b0
            s1 = py + r10 * c0 + r11 * c1 - b1
            s2 = h + r20 * c0 + r21 * c1 - b2
            length = sqrt(s0**2 + s1**2 + s2**2)
            rev = atan2(s2, -(s0 * u0 + s1 * u1)) * _DEG
            cos_sph = (s0 * r02 + s1 * r12 + s2 * r22) / length
            sph = acos(-1.0 if cos_sph <= -1.0 else 1.0 if not cos_sph < 1.0 else cos_sph) * _DEG
            m = min(m, length - s_min, s_max - length, rev - rev_min, rev_max - rev, sph_max - sph)
        cos_tilt = cx * cy
        return min(m, tilt_max - acos(-1.0 if cos_tilt <= -1.0 else 1.0 if not cos_tilt < 1.0 else cos_tilt) * _DEG)

    def feasible(self, alpha_rad: float, beta_rad: float) -> bool:
        return self.margin(alpha_rad, beta_rad) >= 0.0

    def binding_limits(self, phi_rad: float) -> tuple[str, ...]:
        """What stops the tilt in direction φ: the violations just beyond the boundary."""
        rho = self.max_tilt_exact(phi_rad) * (1.0 + 1e-6) + 1e-9
        pose = self.kin.inverse(rho * math.cos(phi_rad), rho * math.sin(phi_rad), self.h_mm)
        return limit_violations(self.kin, self.limits, pose)

    def max_tilt_exact(self, phi_rad: float, tol_rad: float = _TOL_RAD) -> float:
        """Largest ρ such that ρ·(cos φ, sin φ) is reachable (to ``tol_rad``)."""
        c, s = math.cos(phi_rad), math.sin(phi_rad)
        f_hi = self.margin(_RHO_CAP_RAD * c, _RHO_CAP_RAD * s)
        if f_hi >= 0.0:
            return _RHO_CAP_RAD
        return self._root(c, s, 0.0, self.margin(0.0, 0.0), _RHO_CAP_RAD, f_hi, tol_rad)

    def _root(self, c: float, s: float, lo: float, f_lo: float, hi: float, f_hi: float, tol_rad: float) -> float:
        """The reachable end of a bracket [lo reachable, hi not] shrunk to ``tol_rad`` around the boundary.

        Illinois (regula falsi that halves the stale end's value); a point closer than half the tolerance
        to an end is moved to that distance, so a root next to an end closes the bracket at once. After
        ``_ILLINOIS_STEPS`` steps it bisects, so it always ends."""
        side = steps = 0
        while hi - lo > tol_rad:
            steps += 1
            if f_hi != f_lo and steps <= _ILLINOIS_STEPS:
                x = hi - f_hi * (hi - lo) / (f_hi - f_lo)
            else:
                x = 0.5 * (lo + hi)
            x = min(max(x, lo + 0.5 * tol_rad), hi - 0.5 * tol_rad)
            f = self._margin(x * c, x * s)
            if f >= 0.0:
                lo, f_lo = x, f
                if side == 1:
                    f_hi *= 0.5
                side = 1
            else:
                hi, f_hi = x, f
                if side == -1:
                    f_lo *= 0.5
                side = -1
        return lo

    def max_tilt(self, phi_rad: float) -> float:
        """ρ_max(φ) interpolated from the table (fast; may exceed the exact value near corners)."""
        return self._interpolated(*self._position(phi_rad))

    def _interpolated(self, k: int, f: float) -> float:
        return (1.0 - f) * self._rho[k % self._n] + f * self._rho[(k + 1) % self._n]

    def reach_rad(self) -> float:
        """The largest tabulated ρ_max: no reachable tilt is much further from neutral."""
        return max(self._rho)

    def boundary(self) -> list[tuple[float, float]]:
        """(φ, ρ_max) for every tabulated direction, rad."""
        return [(k * self._phi_step, r) for k, r in enumerate(self._rho)]

    def clamp(self, alpha_rad: float, beta_rad: float) -> Clamped:
        """The requested tilt if reachable, else the reachable tilt on its own ray nearest to it.

        The last ``_RECENT`` answers are kept: a tick clamps the setpoint, which changes at the autopilot's
        rate (at most 50 Hz) and not at the tick's, and the limited tilt, which rests on it once it is reached."""
        key = (alpha_rad, beta_rad)
        recent = self._recent
        hit = recent.get(key)
        if hit is not None:
            return hit
        if not (type(alpha_rad) is float and type(beta_rad) is float and alpha_rad - alpha_rad == beta_rad - beta_rad == 0.0):
            _finite("alpha and beta", alpha_rad, beta_rad)  # finite floats pass the test inline; the rest are checked here
        out = self._clamp(alpha_rad, beta_rad)
        if len(recent) >= _RECENT:
            del recent[next(iter(recent))]
        recent[key] = out
        return out

    def _clamp(self, alpha_rad: float, beta_rad: float) -> Clamped:
        """``clamp`` of a finite tilt (``inner_tilt`` and ``max_tilt`` from one ``_position``)."""
        rho = math.hypot(alpha_rad, beta_rad)
        if rho == 0.0:
            return Clamped(0.0, 0.0, False, 1.0)
        k, f = self._position(math.atan2(beta_rad, alpha_rad))
        if rho < self._inner[k % self._n]:
            return Clamped(alpha_rad, beta_rad, False, 1.0)
        rmax = self._interpolated(k, f)
        c, s = alpha_rad / rho, beta_rad / rho
        if rho <= rmax:
            target, f_t = rho, self._margin(alpha_rad, beta_rad)
            if f_t >= 0.0:
                return Clamped(alpha_rad, beta_rad, False, 1.0)
        else:
            target = rmax
            f_t = self._margin(target * c, target * s)
        if f_t < 0.0:
            lo = _BRACKET * target
            f_lo = self._margin(lo * c, lo * s)
            if f_lo < 0.0:
                lo, f_lo = 0.0, self._margin(0.0, 0.0)
            target = self._root(c, s, lo, f_lo, target, f_t, _TOL_RAD)
        scale = target / rho
        return Clamped(target * c, target * s, True, scale)
