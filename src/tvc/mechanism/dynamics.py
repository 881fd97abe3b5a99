"""Dynamics of the 3-RPS thruster (paper section 4), pure, in SI units.

Generalized coordinates q = (α [rad], β [rad], h [m]); the parasitic γ, Px, Py follow from q
(kinematics). The model, by the principle of virtual work:

    J_Lᵀ·F + Q_ext(q, q̇) = M(q)·q̈ + c(q, q̇)

F: the three actuator forces along the legs (N, positive = the leg pushes the platform away from the
base); J_L = dL/dq; Q_ext: generalized forces of gravity, buoyancy, thrust and the duct; M, c: mass
matrix and velocity terms of the platform (mass at its centre of gravity, inertia I_p), the legs
(rotation about their revolute axes with inertia I_i, mass at cg_fraction of their length) and the
actuators' translating parts (m_t at the spherical joint).

A load on a leg that acts at the fraction λ of its length is carried λ by the spherical joint and
(1 - λ) by the revolute joint, as for a leg of uniformly spread mass (λ = ½ reproduces the hand check
of mechanism.md). The duct's lift, drag and pitch moment come from coefficient tables over angle of
attack and flow speed (config ``[duct]``), applied at its centre of pressure on the thrust axis.

Inverse dynamics gives F for a trajectory; ``accelerations`` gives q̈ for F (forward dynamics, used by
the simulator); ``statics`` is the quasi-static case, cross-checked in the tests against a Newton-Euler
equilibrium of the platform (``equilibrium``), which also yields the revolute constraint forces.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from tvc.config import Config, DuctConfig
from tvc.frozen import quick_init
from tvc.mechanism.kinematics import Kinematics

_MM = 1e-3


@quick_init
@dataclass(frozen=True)
class DuctLoads:
    aoa_deg: float
    lift_n: float
    drag_n: float
    moment_nm: float
    force_n: np.ndarray  # base frame, applied at the centre of pressure
    moment_vec_nm: np.ndarray  # base frame, the pitch couple


@dataclass(frozen=True)
class Loads:
    """Which external loads to include; the analyses switch them one by one like the paper's figures."""

    thrust: bool = True
    weight: bool = True
    buoyancy: bool = True
    duct: bool = True


@dataclass(frozen=True)
class Equilibrium:
    forces_n: np.ndarray  # axial actuator forces
    constraint_n: np.ndarray  # force perpendicular to each leg's plane, carried by its revolute joint


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """``np.interp`` for one point (xs increasing, clamped at the ends), without numpy's per-call cost."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    k = bisect.bisect_right(xs, x) - 1
    f = (x - xs[k]) / (xs[k + 1] - xs[k])
    return ys[k] + f * (ys[k + 1] - ys[k])


class _Table2D:
    """Bilinear interpolation over (speed, aoa); clamped at the edges."""

    def __init__(self, speed: tuple[float, ...], aoa_deg: tuple[float, ...], values: tuple[tuple[float, ...], ...]) -> None:
        self.speed = tuple(float(v) for v in speed)
        self.aoa = tuple(float(v) for v in aoa_deg)
        self.values = tuple(tuple(float(v) for v in row) for row in values)

    def __call__(self, speed_ms: float, aoa_deg: float) -> float:
        rows = tuple(_interp(aoa_deg, self.aoa, row) for row in self.values)
        if len(rows) == 1:
            return rows[0]
        return _interp(speed_ms, self.speed, rows)


class DuctModel:
    def __init__(self, duct: DuctConfig, water_density_kg_m3: float) -> None:
        self.cfg = duct
        self.rho = water_density_kg_m3
        self.cl = _Table2D(duct.speed_ms, duct.aoa_deg, duct.lift_coefficient)
        self.cd = _Table2D(duct.speed_ms, duct.aoa_deg, duct.drag_coefficient)
        self.cm = _Table2D(duct.speed_ms, duct.aoa_deg, duct.moment_coefficient)

    def loads(self, normal: np.ndarray, flow_direction: np.ndarray, speed_ms: float) -> DuctLoads:
        """Lift, drag and pitch moment for the thrust axis ``normal`` in a flow along ``flow_direction``.

        Angle of attack: between the duct axis and the flow. Drag acts along the flow; lift is
        perpendicular to it, opposite to the side the duct's aft end is turned to (as a rudder's);
        a positive moment coefficient turns the duct towards a larger angle of attack.
        (Plain floats inside: numpy costs more than the arithmetic on 3-vectors.)
        """
        n0, n1, n2 = float(normal[0]), float(normal[1]), float(normal[2])
        f0, f1, f2 = float(flow_direction[0]), float(flow_direction[1]), float(flow_direction[2])
        cosang = max(-1.0, min(1.0, n0 * f0 + n1 * f1 + n2 * f2))
        aoa_deg = math.degrees(math.acos(cosang))
        l0, l1, l2 = n0 - cosang * f0, n1 - cosang * f1, n2 - cosang * f2
        norm = math.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
        e0, e1, e2 = (l0 / norm, l1 / norm, l2 / norm) if norm > 1e-12 else (0.0, 0.0, 0.0)
        qa = 0.5 * self.rho * speed_ms * speed_ms * self.cfg.reference_area_m2
        lift = qa * self.cl(speed_ms, aoa_deg)
        drag = qa * self.cd(speed_ms, aoa_deg)
        moment = qa * self.cfg.reference_length_m * self.cm(speed_ms, aoa_deg)
        force = np.array((drag * f0 - lift * e0, drag * f1 - lift * e1, drag * f2 - lift * e2))
        axis = (f1 * e2 - f2 * e1, f2 * e0 - f0 * e2, f0 * e1 - f1 * e0)
        return DuctLoads(aoa_deg, lift, drag, moment, force, np.array((moment * axis[0], moment * axis[1], moment * axis[2])))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, the same floats (the same products and differences) at a twentieth of its cost."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def actuator_buoyancy(cfg: Config, leg_m: float) -> tuple[float, float]:
    """(buoyancy [N], fraction of the leg length where it acts) for one actuator of length ``leg_m``.

    ``displacement``: the cylinder (d_r, l_r) from the revolute joint plus the exposed rod (d_t) up to
    the spherical joint, in water of the configured density. ``fixed``: the paper's rounded figure,
    acting at the leg's midpoint.
    """
    a = cfg.actuator
    if a.buoyancy_mode == "fixed":
        return a.buoyancy_fixed_n, 0.5
    lr = a.cylinder_length_mm * _MM
    rod = max(leg_m - lr, 0.0)
    v_cyl = math.pi / 4.0 * (a.cylinder_diameter_mm * _MM) ** 2 * min(lr, leg_m)
    v_rod = math.pi / 4.0 * (a.rod_diameter_mm * _MM) ** 2 * rod
    volume = v_cyl + v_rod
    if volume <= 0.0:
        return 0.0, 0.5
    centroid = (v_cyl * min(lr, leg_m) / 2.0 + v_rod * (lr + rod / 2.0)) / volume
    return cfg.environment.water_density_kg_m3 * cfg.environment.gravity_ms2 * volume, centroid / leg_m


@dataclass(frozen=True)
class _Geometry:
    """The mechanism's constant vectors (m): base joints B and platform joints c as arrays, B and the leg planes u as
    floats."""

    B: np.ndarray
    c: np.ndarray
    B_list: tuple[tuple[float, float, float], ...]
    u_list: tuple[tuple[float, float, float], ...]

    @staticmethod
    def of(kin: Kinematics) -> _Geometry:
        B = np.array(kin.b_mm) * _MM
        return _Geometry(B, np.array(kin.c_mm) * _MM, _rows_of(B), _rows_of(np.array(kin.u)))


def _rows_of(a: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    """A (n, 3) array's rows as tuples of floats."""
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in a)


class _State:
    """Positions (m) and their analytic derivatives in q at one configuration."""

    __slots__ = ("B", "C", "Jth", "Jw", "L", "P", "R", "dC", "dP", "dR", "dn", "jacobians", "normal", "s")

    def __init__(self, kin: Kinematics, q: np.ndarray, geometry: _Geometry) -> None:
        self.jacobians: tuple[dict[str, np.ndarray], np.ndarray, np.ndarray] | None = None  # ``Dynamics._jacobians``'s
        pose, dRs, dps = kin.derivatives(float(q[0]), float(q[1]), float(q[2]) / _MM)
        self.R = np.array(pose.R)
        self.P = np.array(pose.p_mm) * _MM
        self.normal = self.R[:, 2]
        self.B = geometry.B
        # the legs' vectors in floats: the same products, sums (in numpy's order) and quotients as on the 3 × 3 arrays,
        # without numpy's cost per call
        d, L, x, y = [], [], [], []
        for joint, base, u in zip(pose.joints_mm, geometry.B_list, geometry.u_list, strict=True):
            di = (joint[0] * _MM - base[0], joint[1] * _MM - base[1], joint[2] * _MM - base[2])
            d.append(di)
            L.append(math.sqrt(di[0] * di[0] + di[1] * di[1] + di[2] * di[2]))
            x.append(-(di[0] * u[0] + di[1] * u[1] + di[2] * u[2]))
            y.append(di[2])
        self.C = np.array(pose.joints_mm) * _MM
        self.L = np.array(L)
        self.s = np.array([(di[0] / Li, di[1] / Li, di[2] / Li) for di, Li in zip(d, L, strict=True)])
        self.dR = np.array(dRs)  # (k, 3, 3); dR/dh = 0
        self.dP = np.array(dps).T  # (3, k) in mm per (rad, rad, mm)
        self.dP[:, :2] *= _MM
        self.dC = self.dP[None, :, :] + (self.dR @ geometry.c.T).transpose(2, 1, 0)  # (leg, xyz, k)
        self.dn = self.dR[:, :, 2].T  # (xyz, k)
        W = self.dR @ self.R.T  # dR_k Rᵀ, skew
        self.Jw = W[:, (2, 0, 1), (1, 2, 0)].T  # (xyz, k): the axial vector of each skew dR_k Rᵀ
        jth = []  # dθ_i/dq_k of the leg's angle θ_i = atan2(y_i, x_i) in its plane
        for dCi, u, xi, yi in zip(self.dC.tolist(), geometry.u_list, x, y, strict=True):
            r2 = xi * xi + yi * yi
            row = []
            for k in range(3):
                dx = -(dCi[0][k] * u[0] + dCi[1][k] * u[1] + dCi[2][k] * u[2])
                row.append((xi * dCi[2][k] - yi * dx) / r2)
            jth.append(row)
        # (leg, k), in Fortran order as numpy's expression made it: the products with it (BLAS) then sum in the same order
        self.Jth = np.asfortranarray(jth)


@quick_init
@dataclass(frozen=True)
class ExternalForces:
    """The loads as forces at named points of the platform, each leg's share at its spherical joint, and a couple."""

    platform_points: tuple[tuple[str, np.ndarray], ...]
    leg_share: np.ndarray  # (3, 3): one force per leg, N
    couple: np.ndarray  # N·m


class Dynamics:
    def __init__(self, cfg: Config, kin: Kinematics | None = None) -> None:
        self.cfg = cfg
        self.kin = kin or Kinematics(cfg.geometry)
        env = cfg.environment
        self.g_dir = np.array(env.gravity_direction)
        self.flow_dir = np.array(env.flow_direction)
        self.g = env.gravity_ms2
        self.duct = DuctModel(cfg.duct, env.water_density_kg_m3)
        p, a = cfg.platform, cfg.actuator
        self.m_platform = p.weight_n / self.g if self.g > 0 else 0.0
        self.m_leg = a.weight_n / self.g if self.g > 0 else 0.0
        self.I_platform = np.diag(p.inertia_kgm2)
        self.t_axis = np.array(self.kin.t)
        self._geometry = _Geometry.of(self.kin)

    def home_q(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.kin.h_mm * _MM])

    # --------------------------------------------------------------- kinematic derivatives
    def state(self, q: np.ndarray) -> _State:
        return _State(self.kin, np.asarray(q, dtype=float), self._geometry)

    def _points(self, st: _State) -> dict[str, np.ndarray]:
        """Where the loads act, matching the keys of ``_jacobians``."""
        p, a = self.cfg.platform, self.cfg.actuator
        legs_cg = st.B + a.cg_fraction * (st.C - st.B)
        return {
            "P": st.P,
            "platform_cg": st.P + p.cg_mm * _MM * st.normal,
            "platform_cb": st.P + p.cb_mm * _MM * st.normal,
            "duct_cp": st.P + self.cfg.duct.center_of_pressure_mm * _MM * st.normal,
            "C": st.C,
            "legs_cg": legs_cg,
        }

    def _jacobians(self, st: _State) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """d(points)/dq (each (..., 3, 3)), platform ω Jacobian (3, 3), leg angle Jacobian (3 legs, 3); made once a
        state (its terms, the load columns and the velocity terms read them)."""
        if st.jacobians is not None:
            return st.jacobians
        p, a = self.cfg.platform, self.cfg.actuator
        J = {
            "P": st.dP,
            "platform_cg": st.dP + p.cg_mm * _MM * st.dn,
            "platform_cb": st.dP + p.cb_mm * _MM * st.dn,
            "duct_cp": st.dP + self.cfg.duct.center_of_pressure_mm * _MM * st.dn,
            "C": st.dC,
            "legs_cg": a.cg_fraction * st.dC,
        }
        st.jacobians = (J, st.Jw, st.Jth)
        return st.jacobians

    def leg_jacobian(self, q: np.ndarray) -> np.ndarray:
        """dL/dq in SI: m/rad, m/rad, m/m."""
        J = np.array(self.kin.jacobian(float(q[0]), float(q[1]), float(q[2]) / _MM))
        J[:, :2] *= _MM
        return J

    def point_forces(self, q: np.ndarray, forces: tuple[tuple[str, np.ndarray], ...], state: _State | None = None) -> np.ndarray:
        """The generalized forces of forces (base frame, N) at named points of the platform (``P``, ``duct_cp``,
        ``platform_cg``, ``platform_cb``), one column each: what a load estimator solves for (``state``: ``state(q)``,
        when already made)."""
        st = self.state(np.asarray(q, dtype=float)) if state is None else state
        J, _, _ = self._jacobians(st)
        return np.array([f @ J[point] for point, f in forces]).T

    # --------------------------------------------------------------- loads
    def duct_loads(self, st: _State, speed_ms: float | None = None) -> DuctLoads:
        v = self.cfg.environment.flow_speed_ms if speed_ms is None else speed_ms
        return self.duct.loads(st.normal, self.flow_dir, v)

    def generalized_loads(self, q: np.ndarray, loads: Loads = Loads(), flow_speed_ms: float | None = None) -> np.ndarray:
        """Q_ext: the generalized forces of the external loads at q."""
        st = self.state(q)
        J, Jw, _ = self._jacobians(st)
        forces = self.external_forces(st, loads, flow_speed_ms)
        Q = np.zeros(3)
        for point, f in forces.platform_points:
            Q += f @ J[point]
        for i in range(3):
            Q += forces.leg_share[i] @ J["C"][i]
        Q += forces.couple @ Jw
        return Q

    def external_forces(self, st: _State, loads: Loads = Loads(), flow_speed_ms: float | None = None) -> ExternalForces:
        """The loads as forces at points: on the platform, and each leg's share at its spherical joint."""
        p, a = self.cfg.platform, self.cfg.actuator
        gvec = self.g_dir
        plat: list[tuple[str, np.ndarray]] = []
        couple = np.zeros(3)
        leg_share = np.zeros((3, 3))
        if loads.weight:
            plat.append(("platform_cg", p.weight_n * gvec))
            leg_share += a.cg_fraction * a.weight_n * gvec
        if loads.buoyancy:
            plat.append(("platform_cb", -p.buoyancy_n * gvec))
            for i in range(3):
                fb, frac = actuator_buoyancy(self.cfg, float(st.L[i]))
                leg_share[i] += -frac * fb * gvec
        if loads.thrust:
            plat.append(("P", p.thrust_sign * p.thrust_n * st.normal))
        if loads.duct:
            d = self.duct_loads(st, flow_speed_ms)
            plat.append(("duct_cp", d.force_n))
            couple = couple + d.moment_vec_nm
        return ExternalForces(tuple(plat), leg_share, couple)

    # --------------------------------------------------------------- mass matrix and velocity terms
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        st = self.state(q)
        return self._mass(st, *self._jacobians(st))

    def _mass(self, st: _State, J: dict[str, np.ndarray], Jw: np.ndarray, Jth: np.ndarray) -> np.ndarray:
        a = self.cfg.actuator
        M = self.m_platform * J["platform_cg"].T @ J["platform_cg"]
        Iw = st.R @ self.I_platform @ st.R.T
        M += Jw.T @ Iw @ Jw
        legs_cg, C = J["legs_cg"].reshape(9, 3), J["C"].reshape(9, 3)  # the three legs stacked: Σ_i J_iᵀ J_i = JᵀJ
        M += self.m_leg * legs_cg.T @ legs_cg + a.moving_mass_kg * C.T @ C + a.inertia_kgm2[0] * Jth.T @ Jth
        return np.asarray(M)

    def velocity_terms(self, q: np.ndarray, qd: np.ndarray, st0: _State | None = None) -> np.ndarray:
        """c(q, q̇): Coriolis and centripetal generalized forces (``st0``: the state at q, when already known)."""
        speed = float(np.linalg.norm(qd))
        if speed == 0.0:
            return np.zeros(3)
        a = self.cfg.actuator
        h = 1e-5
        u = qd / speed
        st0 = self.state(q) if st0 is None else st0
        J, Jw, Jth = self._jacobians(st0)
        Jp, Jw_p, Jth_p = self._jacobians(self.state(q + h * u))
        Jm, Jw_m, Jth_m = self._jacobians(self.state(q - h * u))
        k = speed / (2 * h)
        acc = {name: (Jp[name] - Jm[name]) @ qd * k for name in ("platform_cg", "C", "legs_cg")}
        w = Jw @ qd
        wdot = (Jw_p - Jw_m) @ qd * k
        th_acc = (Jth_p - Jth_m) @ qd * k
        Iw = st0.R @ self.I_platform @ st0.R.T
        c = self.m_platform * acc["platform_cg"] @ J["platform_cg"]
        c += (Iw @ wdot + _cross(w, Iw @ w)) @ Jw
        for i in range(3):
            c += self.m_leg * acc["legs_cg"][i] @ J["legs_cg"][i]
            c += a.moving_mass_kg * acc["C"][i] @ J["C"][i]
            c += a.inertia_kgm2[0] * th_acc[i] * Jth[i]
        return np.asarray(c)

    def terms(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        loads: Loads = Loads(),
        flow_speed_ms: float | None = None,
        state: _State | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(M, Q_ext, c, J_L) at (q, q̇) in one pass (what a simulator step needs; ``state``: ``state(q)``, when
        already made)."""
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        st = self.state(q) if state is None else state
        J, Jw, Jth = self._jacobians(st)
        M = self._mass(st, J, Jw, Jth)
        forces = self.external_forces(st, loads, flow_speed_ms)
        Q = sum((f @ J[point] for point, f in forces.platform_points), np.zeros(3))
        Q = Q + sum(forces.leg_share[i] @ J["C"][i] for i in range(3)) + forces.couple @ Jw
        J_L = (st.s[:, :, None] * st.dC).sum(axis=1)  # dL_i/dq = s_i · dC_i/dq: leg_jacobian without a second pass
        return M, Q, self.velocity_terms(q, qd, st), J_L  # c = 0 at once when q̇ = 0

    # --------------------------------------------------------------- the equations of motion
    def actuator_forces(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, loads: Loads = Loads(), flow_speed_ms: float | None = None
    ) -> np.ndarray:
        """Inverse dynamics: the actuator forces that produce q̈ at (q, q̇)."""
        q, qd, qdd = (np.asarray(x, dtype=float) for x in (q, qd, qdd))
        rhs = self.mass_matrix(q) @ qdd + self.velocity_terms(q, qd) - self.generalized_loads(q, loads, flow_speed_ms)
        return np.linalg.solve(self.leg_jacobian(q).T, rhs)

    def accelerations(
        self, q: np.ndarray, qd: np.ndarray, forces_n: np.ndarray, loads: Loads = Loads(), flow_speed_ms: float | None = None
    ) -> np.ndarray:
        """Forward dynamics: q̈ for actuator forces F at (q, q̇)."""
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        rhs = (
            self.leg_jacobian(q).T @ np.asarray(forces_n, dtype=float)
            + self.generalized_loads(q, loads, flow_speed_ms)
            - self.velocity_terms(q, qd)
        )
        return np.linalg.solve(self.mass_matrix(q), rhs)

    def statics(self, q: np.ndarray, loads: Loads = Loads(), flow_speed_ms: float | None = None) -> np.ndarray:
        """Quasi-static actuator forces holding the platform at q (virtual work)."""
        q = np.asarray(q, dtype=float)
        return -np.linalg.solve(self.leg_jacobian(q).T, self.generalized_loads(q, loads, flow_speed_ms))

    def equilibrium(self, q: np.ndarray, loads: Loads = Loads(), flow_speed_ms: float | None = None) -> Equilibrium:
        """Newton-Euler statics of the platform: axial forces a_i·s_i and revolute constraints b_i·t_i.

        Each massless-equivalent leg can push on the platform only along itself and along its revolute
        axis (its moment about that axis must vanish), so six unknowns meet the platform's six equations.
        """
        st = self.state(np.asarray(q, dtype=float))
        ext = self.external_forces(st, loads, flow_speed_ms)
        points = self._points(st)
        F = np.zeros(3)
        M = np.array(ext.couple, dtype=float)
        for name, f in ext.platform_points:
            F += f
            M += np.cross(points[name] - st.P, f)
        for i in range(3):
            F += ext.leg_share[i]
            M += np.cross(st.C[i] - st.P, ext.leg_share[i])
        A = np.zeros((6, 6))
        for i in range(3):
            r = st.C[i] - st.P
            A[:3, i] = st.s[i]
            A[3:, i] = np.cross(r, st.s[i])
            A[:3, 3 + i] = self.t_axis[i]
            A[3:, 3 + i] = np.cross(r, self.t_axis[i])
        x = np.linalg.solve(A, -np.concatenate([F, M]))
        return Equilibrium(x[:3], x[3:])
