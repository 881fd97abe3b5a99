"""3-RPS kinematics, pure (no I/O, no clock). Conventions of shared/design/mechanism.md.

Frame O-xyz on the base, z towards the propeller. Legs at azimuth -90°, 30°, 150°;
B_i = r1·u_i + (0, 0, h_r), C_i = p + R·(r2·u_i), R = Rz(γ)·Ry(β)·Rx(α), L_i = |C_i - B_i|.
Each leg moves in the vertical plane through z and A_i; that constraint fixes the parasitic motion:
γ = atan2(sin α sin β, cos α + cos β), Px = r2·R[0][1], Py = (r2/2)·(R[0][0] - R[1][1]).

Lengths are in mm, angles in rad. The hot paths (IK, FK) use plain floats: they run every control tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvc.config import GeometryConfig, LimitsConfig
from tvc.errors import ForwardKinematicsError, InputError, WorkspaceError
from tvc.frozen import quick_init
from tvc.mechanism.spatial import Mat3, Vec3, all_finite, rotation_zyx, solve3

LEG_AZIMUTH_DEG = (-90.0, 30.0, 150.0)
_SQRT3 = math.sqrt(3.0)
# A warm start is trusted only when the legs turned less than this since the previous solution;
# a larger jump may have crossed to another assembly mode, so the solver re-follows the home branch.
_WARM_STEP_MAX_RAD = 0.15
_CONTINUATION_STEPS_MAX = 1000  # the home-branch continuation takes 10 mm steps, at most this many
# the thrust-direction solve converges on every direction within this cone around z (checked on the whole cone
# in test_kinematics.py; at 80° it fails on a sixth of the azimuths); no reachable tilt is near it
DIRECTION_CONE_RAD = math.radians(60.0)
NO_AZIMUTH = 1e-9  # a direction closer than this (sine) to -z has no azimuth to turn along


@quick_init
@dataclass(frozen=True)
class Pose:
    """Platform pose with the leg lengths that produce it."""

    alpha_rad: float
    beta_rad: float
    gamma_rad: float
    p_mm: Vec3
    R: Mat3
    legs_mm: Vec3
    joints_mm: tuple[Vec3, Vec3, Vec3]  # C_i, the spherical joint centres in the base frame

    @property
    def normal(self) -> Vec3:
        """The platform normal (thrust axis), third column of R."""
        return (self.R[0][2], self.R[1][2], self.R[2][2])


@quick_init
@dataclass(frozen=True)
class FKSolution:
    pose: Pose
    leg_angles_rad: Vec3  # θ_i: leg i against the base plane, in its radial plane; warm start for the next solve
    residual_mm: float
    iterations: int
    branch: str  # "home": the assembly mode connected to the home pose


@dataclass(frozen=True)
class JointAngles:
    revolute_deg: Vec3  # leg against the base plane on the inner side, in the leg's plane (82.875° at home)
    spherical_deg: Vec3  # leg against the platform normal (7.125° at home)


def parasitic_gamma(alpha_rad: float, beta_rad: float) -> float:
    """The dependent rotation about z that keeps every leg in its radial plane."""
    return math.atan2(math.sin(alpha_rad) * math.sin(beta_rad), math.cos(alpha_rad) + math.cos(beta_rad))


def _finite(name: str, *values: float) -> None:
    if not all_finite(*values):
        raise InputError(f"{name} must be finite numbers, got {values!r}")


class Kinematics:
    """Inverse and forward kinematics, Jacobian and joint angles for one geometry."""

    def __init__(self, geometry: GeometryConfig) -> None:
        self.geometry = geometry
        r1, r2, hr = geometry.base_radius_mm, geometry.platform_radius_mm, geometry.revolute_height_mm
        self.r1_mm, self.r2_mm, self.hr_mm = r1, r2, hr
        self._leg_spread_max_mm = _SQRT3 * (r1 + r2)  # |L_i - L_j| <= |A_i - A_j| + |C_i - C_j| for any pose
        self.h_mm = geometry.home_height_mm
        self.u: tuple[Vec3, Vec3, Vec3] = tuple(  # type: ignore[assignment]
            (math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0) for a in LEG_AZIMUTH_DEG
        )
        self.t: tuple[Vec3, Vec3, Vec3] = tuple((-u[1], u[0], 0.0) for u in self.u)  # type: ignore[assignment]
        self.b_mm: tuple[Vec3, Vec3, Vec3] = tuple((r1 * u[0], r1 * u[1], hr) for u in self.u)  # type: ignore[assignment]
        self.c_mm: tuple[Vec3, Vec3, Vec3] = tuple((r2 * u[0], r2 * u[1], 0.0) for u in self.u)  # type: ignore[assignment]
        self.home_leg_mm = math.hypot(r1 - r2, self.h_mm - hr)
        self.home_leg_angle_rad = math.atan2(self.h_mm - hr, r2 - r1)  # θ of the FK unknowns, from +u_i
        self.home = self.inverse(0.0, 0.0)

    # ----------------------------------------------------------------- inverse
    def inverse(self, alpha_rad: float, beta_rad: float, h_mm: float | None = None) -> Pose:
        """Tilt (α, β) and height h (default: home height) → leg lengths and full pose."""
        h = self.h_mm if h_mm is None else h_mm
        _finite("alpha, beta and h", alpha_rad, beta_rad, h)
        gamma = parasitic_gamma(alpha_rad, beta_rad)
        R = rotation_zyx(alpha_rad, beta_rad, gamma)
        r2 = self.r2_mm
        p = (r2 * R[0][1], 0.5 * r2 * (R[0][0] - R[1][1]), h)
        return self._pose(alpha_rad, beta_rad, gamma, p, R)

    def _pose(self, alpha: float, beta: float, gamma: float, p: Vec3, R: Mat3) -> Pose:
        joints = []
        legs = []
        for c, b in zip(self.c_mm, self.b_mm):
            cx = p[0] + R[0][0] * c[0] + R[0][1] * c[1]
            cy = p[1] + R[1][0] * c[0] + R[1][1] * c[1]
            cz = p[2] + R[2][0] * c[0] + R[2][1] * c[1]
            joints.append((cx, cy, cz))
            legs.append(math.sqrt((cx - b[0]) ** 2 + (cy - b[1]) ** 2 + (cz - b[2]) ** 2))
        return Pose(alpha, beta, gamma, p, R, (legs[0], legs[1], legs[2]), (joints[0], joints[1], joints[2]))

    def legs(self, alpha_rad: float, beta_rad: float, h_mm: float | None = None) -> Vec3:
        """``inverse(...).legs_mm``, bit for bit, without building the pose (the controller's every tick)."""
        h = self.h_mm if h_mm is None else h_mm
        _finite("alpha, beta and h", alpha_rad, beta_rad, h)
        (r00, r01, _), (r10, r11, _), (r20, r21, _) = rotation_zyx(alpha_rad, beta_rad, parasitic_gamma(alpha_rad, beta_rad))
        r2 = self.r2_mm
        px, py = r2 * r01, 0.5 * r2 * (r00 - r11)
        (c0, c1, c2), (b0, b1, b2) = self.c_mm, self.b_mm
        return (
            math.sqrt((px + r00 * c0[0] + r01 * c0[1] - b0[0]) ** 2 + (py + r10 * c0[0] + r11 * c0[1] - b0[1]) ** 2
                      + (h + r20 * c0[0] + r21 * c0[1] - b0[2]) ** 2),
            math.sqrt((px + r00 * c1[0] + r01 * c1[1] - b1[0]) ** 2 + (py + r10 * c1[0] + r11 * c1[1] - b1[1]) ** 2
                      + (h + r20 * c1[0] + r21 * c1[1] - b1[2]) ** 2),
            math.sqrt((px + r00 * c2[0] + r01 * c2[1] - b2[0]) ** 2 + (py + r10 * c2[0] + r11 * c2[1] - b2[1]) ** 2
                      + (h + r20 * c2[0] + r21 * c2[1] - b2[2]) ** 2),
        )  # fmt: skip

    def leg_lengths_mm(self, alpha_rad: float, beta_rad: float, h_mm: float) -> Vec3:
        """The leg lengths of ``inverse`` alone, for finite arguments, without building the pose (the
        simulator's plant needs them every physics step)."""
        R = rotation_zyx(alpha_rad, beta_rad, parasitic_gamma(alpha_rad, beta_rad))
        r2 = self.r2_mm
        px, py = r2 * R[0][1], 0.5 * r2 * (R[0][0] - R[1][1])
        (r00, r01, _), (r10, r11, _), (r20, r21, _) = R
        out = []
        for c, b in zip(self.c_mm, self.b_mm):
            dx = px + r00 * c[0] + r01 * c[1] - b[0]
            dy = py + r10 * c[0] + r11 * c[1] - b[1]
            dz = h_mm + r20 * c[0] + r21 * c[1] - b[2]
            out.append(math.sqrt(dx * dx + dy * dy + dz * dz))
        return (out[0], out[1], out[2])

    # ----------------------------------------------------------------- forward
    def forward(
        self, legs_mm: tuple[float, float, float], guess_rad: Vec3 | None = None, tol_mm: float = 1e-9, max_iter: int = 25
    ) -> FKSolution:
        """Leg lengths → pose, on the assembly mode connected to home.

        With ``guess_rad`` (the previous solution's leg angles) a few Newton steps suffice. Without it,
        or when the warm start fails or lands far from the guess, the solver follows the home branch by
        continuation from the home leg lengths. Raises ForwardKinematicsError when no pose on that
        branch fits.
        """
        if len(legs_mm) != 3:
            raise InputError(f"forward kinematics needs 3 leg lengths, got {len(legs_mm)}")
        _finite("leg lengths", *legs_mm)
        if min(legs_mm) <= 0.0:
            raise InputError(f"leg lengths must be positive, got {legs_mm!r}")
        legs = (float(legs_mm[0]), float(legs_mm[1]), float(legs_mm[2]))
        if max(legs) - min(legs) > self._leg_spread_max_mm:
            raise ForwardKinematicsError(
                legs, math.inf, f"the lengths differ by more than {self._leg_spread_max_mm:.1f} mm: no pose has them"
            )
        if guess_rad is not None:
            theta, res, it = self._newton(legs, guess_rad, tol_mm, max_iter)
            g0, g1, g2 = guess_rad
            near = max(abs(theta[0] - g0), abs(theta[1] - g1), abs(theta[2] - g2)) <= _WARM_STEP_MAX_RAD
            if res <= tol_mm * 1e3 and near and self._on_home_branch(theta):
                sol = self._solution(legs, theta, res, it)
                if sol is not None:
                    return sol
        theta, res, it = self._continuation(legs, tol_mm, max_iter)
        sol = self._solution(legs, theta, res, it)
        if sol is None:
            raise ForwardKinematicsError(legs, res, "the solution is not the upright mode connected to home")
        return sol

    def _constraints(self, legs: Vec3, theta: Vec3) -> tuple[Vec3, tuple[Vec3, Vec3, Vec3]]:
        """f_ij = |C_i - C_j|² - 3 r2² for (1,2), (2,3), (3,1) and its Jacobian in θ (unrolled: it runs twice a tick)."""
        r1, hr = self.r1_mm, self.hr_mm
        L0, L1, L2 = legs
        c0, s0 = math.cos(theta[0]), math.sin(theta[0])
        c1, s1 = math.cos(theta[1]), math.sin(theta[1])
        c2, s2 = math.cos(theta[2]), math.sin(theta[2])
        p0, p1, p2 = r1 + L0 * c0, r1 + L1 * c1, r1 + L2 * c2  # ρ_i
        z0, z1, z2 = hr + L0 * s0, hr + L1 * s1, hr + L2 * s2
        dp0, dp1, dp2 = -L0 * s0, -L1 * s1, -L2 * s2  # dρ_i/dθ_i
        dz0, dz1, dz2 = L0 * c0, L1 * c1, L2 * c2  # dz_i/dθ_i
        target = 3.0 * self.r2_mm * self.r2_mm
        d01, d12, d20 = z0 - z1, z1 - z2, z2 - z0
        f = (
            p0 * p0 + p1 * p1 + p0 * p1 + d01 * d01 - target,
            p1 * p1 + p2 * p2 + p1 * p2 + d12 * d12 - target,
            p2 * p2 + p0 * p0 + p2 * p0 + d20 * d20 - target,
        )
        jac = (
            ((2.0 * p0 + p1) * dp0 + 2.0 * d01 * dz0, (2.0 * p1 + p0) * dp1 - 2.0 * d01 * dz1, 0.0),
            (0.0, (2.0 * p1 + p2) * dp1 + 2.0 * d12 * dz1, (2.0 * p2 + p1) * dp2 - 2.0 * d12 * dz2),
            ((2.0 * p0 + p2) * dp0 - 2.0 * d20 * dz0, 0.0, (2.0 * p2 + p0) * dp2 + 2.0 * d20 * dz2),
        )
        return f, jac

    def _residual_mm(self, f: Vec3) -> float:
        # |C_i - C_j| - √3 r2 ≈ f / (2 √3 r2)
        return max(abs(f[0]), abs(f[1]), abs(f[2])) / (2.0 * _SQRT3 * self.r2_mm)

    def _newton(self, legs: Vec3, theta0: Vec3, tol_mm: float, max_iter: int) -> tuple[Vec3, float, int]:
        t0, t1, t2 = theta0
        res = math.inf
        for it in range(1, max_iter + 1):
            f, J = self._constraints(legs, (t0, t1, t2))
            res = self._residual_mm(f)
            if res <= tol_mm:
                return (t0, t1, t2), res, it - 1
            d = solve3(J, f)
            if d is None:
                return (t0, t1, t2), math.inf, it
            step = max(abs(d[0]), abs(d[1]), abs(d[2]))
            scale = 1.0 if step <= 0.2 else 0.2 / step  # keep steps small: no jumping between modes
            t0, t1, t2 = t0 - scale * d[0], t1 - scale * d[1], t2 - scale * d[2]
        f, _ = self._constraints(legs, (t0, t1, t2))
        return (t0, t1, t2), self._residual_mm(f), max_iter

    def _continuation(self, legs: Vec3, tol_mm: float, max_iter: int) -> tuple[Vec3, float, int]:
        home = self.home_leg_mm
        span = max(abs(x - home) for x in legs)
        steps = min(_CONTINUATION_STEPS_MAX, max(1, math.ceil(span / 10.0)))
        theta: Vec3 = (self.home_leg_angle_rad, self.home_leg_angle_rad, self.home_leg_angle_rad)
        total = 0
        res = 0.0
        for k in range(1, steps + 1):
            s = k / steps
            target = tuple(home + s * (x - home) for x in legs)
            theta, res, it = self._newton(target, theta, tol_mm, max_iter)  # type: ignore[arg-type]
            total += it
            if not math.isfinite(res) or res > tol_mm * 1e3:
                raise ForwardKinematicsError(
                    legs, res, f"no assembly mode on the home branch fits (continuation stopped at {s:.0%} of the way)"
                )
        if not self._on_home_branch(theta):
            raise ForwardKinematicsError(legs, res, "the solution left the home branch")
        return theta, res, total

    def _on_home_branch(self, theta: Vec3) -> bool:
        return 0.0 < theta[0] < math.pi and 0.0 < theta[1] < math.pi and 0.0 < theta[2] < math.pi

    def _solution(self, legs: Vec3, theta: Vec3, res: float, it: int) -> FKSolution | None:
        """The pose for solved leg angles; None when it is not the upright, unturned home mode."""
        r1, hr, r2 = self.r1_mm, self.hr_mm, self.r2_mm
        C = []
        for i in range(3):
            rho = r1 + legs[i] * math.cos(theta[i])
            C.append((rho * self.u[i][0], rho * self.u[i][1], hr + legs[i] * math.sin(theta[i])))
        c1, c2, c3 = C
        p = ((c1[0] + c2[0] + c3[0]) / 3.0, (c1[1] + c2[1] + c3[1]) / 3.0, (c1[2] + c2[2] + c3[2]) / 3.0)
        k0 = 1.0 / (_SQRT3 * r2)
        k1 = 1.0 / (3.0 * r2)
        x = ((c2[0] - c3[0]) * k0, (c2[1] - c3[1]) * k0, (c2[2] - c3[2]) * k0)
        y = ((c2[0] + c3[0] - 2.0 * c1[0]) * k1, (c2[1] + c3[1] - 2.0 * c1[1]) * k1, (c2[2] + c3[2] - 2.0 * c1[2]) * k1)
        z = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
        R: Mat3 = ((x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2]))
        if R[2][2] <= 0.0 or R[0][0] <= 0.0 or R[1][1] <= 0.0:
            return None
        alpha = math.atan2(R[2][1], R[2][2])
        beta = math.atan2(-R[2][0], math.hypot(R[2][1], R[2][2]))
        gamma = math.atan2(R[1][0], R[0][0])
        pose = Pose(alpha, beta, gamma, p, R, legs, (c1, c2, c3))
        return FKSolution(pose, theta, res, it, "home")

    # ----------------------------------------------------------------- Jacobian
    def derivatives(
        self, alpha_rad: float, beta_rad: float, h_mm: float | None = None
    ) -> tuple[Pose, tuple[Mat3, Mat3, Mat3], tuple[Vec3, Vec3, Vec3]]:
        """The pose with dR/dq and dp/dq for q = (α, β, h), parasitic motion included (mm, rad)."""
        pose = self.inverse(alpha_rad, beta_rad, h_mm)
        a, b, g = alpha_rad, beta_rad, pose.gamma_rad
        ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
        num, den = sa * sb, ca + cb
        q = num * num + den * den
        g_a = (den * ca * sb + num * sa) / q
        g_b = (den * sa * cb + num * sb) / q
        dRa = (
            (0.0, cg * sb * ca + sg * sa, -cg * sb * sa + sg * ca),
            (0.0, sg * sb * ca - cg * sa, -sg * sb * sa - cg * ca),
            (0.0, cb * ca, -cb * sa),
        )
        dRb = ((-cg * sb, cg * cb * sa, cg * cb * ca), (-sg * sb, sg * cb * sa, sg * cb * ca), (-cb, -sb * sa, -sb * ca))
        dRg = (
            (-sg * cb, -sg * sb * sa - cg * ca, -sg * sb * ca + cg * sa),
            (cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa),
            (0.0, 0.0, 0.0),
        )
        dR_alpha = tuple(tuple(dRa[r][c] + dRg[r][c] * g_a for c in range(3)) for r in range(3))
        dR_beta = tuple(tuple(dRb[r][c] + dRg[r][c] * g_b for c in range(3)) for r in range(3))
        zero: Mat3 = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        r2 = self.r2_mm
        dps = tuple((r2 * dR[0][1], 0.5 * r2 * (dR[0][0] - dR[1][1]), 0.0) for dR in (dR_alpha, dR_beta))
        return pose, (dR_alpha, dR_beta, zero), (dps[0], dps[1], (0.0, 0.0, 1.0))  # type: ignore[return-value]

    def jacobian(self, alpha_rad: float, beta_rad: float, h_mm: float | None = None) -> tuple[Vec3, Vec3, Vec3]:
        """dL_i/d(α, β, h): rows are legs; columns mm/rad, mm/rad, mm/mm. Parasitic motion included."""
        pose, dRs, dps = self.derivatives(alpha_rad, beta_rad, h_mm)
        rows = []
        for i in range(3):
            C, B, L, c = pose.joints_mm[i], self.b_mm[i], pose.legs_mm[i], self.c_mm[i]
            s = ((C[0] - B[0]) / L, (C[1] - B[1]) / L, (C[2] - B[2]) / L)
            row = []
            for dR, dp in zip(dRs, dps):
                dC = [dp[m] + dR[m][0] * c[0] + dR[m][1] * c[1] for m in range(3)]
                row.append(s[0] * dC[0] + s[1] * dC[1] + s[2] * dC[2])
            rows.append((row[0], row[1], row[2]))
        return (rows[0], rows[1], rows[2])

    # ----------------------------------------------------------------- joints
    def joint_angles(self, pose: Pose) -> JointAngles:
        rev = []
        sph = []
        n = pose.normal
        for i in range(3):
            C, B, u = pose.joints_mm[i], self.b_mm[i], self.u[i]
            s = (C[0] - B[0], C[1] - B[1], C[2] - B[2])
            L = math.sqrt(s[0] ** 2 + s[1] ** 2 + s[2] ** 2)
            rev.append(math.degrees(math.atan2(s[2], -(s[0] * u[0] + s[1] * u[1]))))
            cosang = max(-1.0, min(1.0, (s[0] * n[0] + s[1] * n[1] + s[2] * n[2]) / L))
            sph.append(math.degrees(math.acos(cosang)))
        return JointAngles((rev[0], rev[1], rev[2]), (sph[0], sph[1], sph[2]))

    # ----------------------------------------------------------------- thrust direction
    @staticmethod
    def normal(alpha_rad: float, beta_rad: float) -> Vec3:
        """Unit thrust axis (platform normal) in the base frame for a tilt."""
        R = rotation_zyx(alpha_rad, beta_rad, parasitic_gamma(alpha_rad, beta_rad))
        return (R[0][2], R[1][2], R[2][2])

    @staticmethod
    def tilt_for_direction(direction: Vec3, tol: float = 1e-12) -> tuple[float, float]:
        """The tilt (α, β) whose platform normal points along ``direction``: within ``DIRECTION_CONE_RAD`` of
        the base normal z, else InputError (``tilt_toward`` turns any direction into that cone)."""
        _finite("direction", *direction)
        norm = math.hypot(*direction)
        if norm < 1e-12 or direction[2] <= 0.0:
            raise InputError(f"a thrust direction needs a positive z component, got {direction!r}")
        d = (direction[0] / norm, direction[1] / norm, direction[2] / norm)
        if math.atan2(math.hypot(d[0], d[1]), d[2]) > DIRECTION_CONE_RAD + 1e-12:
            raise InputError(f"a thrust direction more than {math.degrees(DIRECTION_CONE_RAD):g}° off z, got {direction!r}")
        return Kinematics._solve_direction(d, tol)

    @staticmethod
    def tilt_toward(direction: Vec3, cone_rad: float = DIRECTION_CONE_RAD) -> tuple[float, float] | None:
        """The tilt whose thrust axis points along ``direction``, for any direction: one more than ``cone_rad``
        (at most ``DIRECTION_CONE_RAD``) off the base normal z is first turned back onto that cone on its own
        azimuth, so the axis turns towards it as far as the cone allows. None only where no such tilt is
        defined: a zero or non-finite vector, or one pointing straight back (within ``NO_AZIMUTH`` of -z)."""
        if not all_finite(*direction):
            return None
        norm = math.hypot(*direction)
        if not 0.0 < norm < math.inf:
            return None
        d = (direction[0] / norm, direction[1] / norm, direction[2] / norm)
        cone = min(max(cone_rad, 0.0), DIRECTION_CONE_RAD)
        lateral = math.hypot(d[0], d[1])
        if math.atan2(lateral, d[2]) > cone:
            if lateral < NO_AZIMUTH and d[2] < 0.0:
                return None
            s = math.sin(cone) / lateral
            d = (d[0] * s, d[1] * s, math.cos(cone))
        return Kinematics._solve_direction(d, 1e-12)

    @staticmethod
    def _solve_direction(d: Vec3, tol: float) -> tuple[float, float]:
        """Newton on the unit direction ``d`` (at most ``DIRECTION_CONE_RAD`` off z, where it converges)."""
        a = -math.asin(max(-1.0, min(1.0, d[1])))
        b = math.atan2(d[0], d[2])
        for _ in range(30):
            n = Kinematics.normal(a, b)
            ex, ey = n[0] - d[0], n[1] - d[1]
            if abs(ex) < tol and abs(ey) < tol:
                break
            eps = 1e-7
            na, nb = Kinematics.normal(a + eps, b), Kinematics.normal(a, b + eps)
            j00, j01 = (na[0] - n[0]) / eps, (nb[0] - n[0]) / eps
            j10, j11 = (na[1] - n[1]) / eps, (nb[1] - n[1]) / eps
            det = j00 * j11 - j01 * j10
            a -= (j11 * ex - j01 * ey) / det
            b -= (-j10 * ex + j00 * ey) / det
        return a, b


def tilt_angle_rad(alpha_rad: float, beta_rad: float) -> float:
    """Angle between the thrust axis and the base normal z (γ does not change it)."""
    return math.acos(max(-1.0, min(1.0, math.cos(alpha_rad) * math.cos(beta_rad))))


def limit_margin(kin: Kinematics, limits: LimitsConfig, pose: Pose) -> float:
    """The smallest slack of every stroke (mm), joint-angle and tilt (deg) limit: ≥ 0 exactly when
    ``limit_violations`` is empty. Continuous in the pose, so the workspace boundary is its root."""
    m = min(min(L - limits.stroke_min_mm, limits.stroke_max_mm - L) for L in pose.legs_mm)
    ja = kin.joint_angles(pose)
    for a in ja.revolute_deg:
        m = min(m, a - limits.revolute_min_deg, limits.revolute_max_deg - a)
    for a in ja.spherical_deg:
        m = min(m, limits.spherical_max_deg - a)
    return min(m, limits.tilt_max_deg - math.degrees(tilt_angle_rad(pose.alpha_rad, pose.beta_rad)))


def limit_violations(kin: Kinematics, limits: LimitsConfig, pose: Pose) -> tuple[str, ...]:
    """Every stroke, joint-angle and tilt limit the pose breaks, as readable text; empty when inside."""
    out = []
    for i, L in enumerate(pose.legs_mm, start=1):
        if limits.stroke_min_mm > L:
            out.append(f"leg {i} length {L:.3f} mm < stroke_min_mm {limits.stroke_min_mm}")
        elif limits.stroke_max_mm < L:
            out.append(f"leg {i} length {L:.3f} mm > stroke_max_mm {limits.stroke_max_mm}")
    ja = kin.joint_angles(pose)
    for i, a in enumerate(ja.revolute_deg, start=1):
        if not limits.revolute_min_deg <= a <= limits.revolute_max_deg:
            out.append(f"leg {i} revolute angle {a:.3f}° outside [{limits.revolute_min_deg}, {limits.revolute_max_deg}]°")
    for i, a in enumerate(ja.spherical_deg, start=1):
        if a > limits.spherical_max_deg:
            out.append(f"leg {i} spherical angle {a:.3f}° > spherical_max_deg {limits.spherical_max_deg}")
    tilt = math.degrees(tilt_angle_rad(pose.alpha_rad, pose.beta_rad))
    if tilt > limits.tilt_max_deg:
        out.append(f"tilt {tilt:.3f}° > tilt_max_deg {limits.tilt_max_deg}")
    return tuple(out)


def check_pose(kin: Kinematics, limits: LimitsConfig, pose: Pose) -> Pose:
    """Return the pose, or raise WorkspaceError listing what it violates."""
    v = limit_violations(kin, limits, pose)
    if v:
        raise WorkspaceError(v)
    return pose
