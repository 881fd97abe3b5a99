"""The 3-RPS mechanism as the actuators feel it: forward dynamics of tvc.mechanism.dynamics, fixed step. Pure.

Each step integrates M(q)·q̈ = J_Lᵀ·F + Q_ext(q) - c(q, q̇) with the actuators' forces
F = F_explicit - D·L̇ (the damping part implicit, so the stiff actuator loop stays stable at 1 kHz),
then applies velocity constraints in leg space: a braked or jammed leg does not move, a leg at a
mechanical end stop (``sim.end_stop_margin_mm`` beyond the stroke) does not move further out, no leg moves faster than the
actuator's speed limit. The constraint
impulses are the forces the brake, the jam or the end stop carry. M, Q_ext, c and J_L are recomputed at
``sim.model_refresh_hz`` and held in between (they change little in a few milliseconds); the leg
lengths come from the exact inverse kinematics every step.

Extra loads (``ExtraLoads``, issue 16.3/16.4: what a fouled or worn thruster feels and the driver's model does
not know): a lateral force at the duct's centre of pressure, part of Q_ext; per-leg viscous friction, added to
the implicit damping D; per-leg Coulomb friction, a bounded impulse per step (|f| ≤ F_c) solved by projected
Gauss-Seidel with the legs' coupling: a leg the friction can stop sticks (no chatter at zero velocity), one it
cannot slides against ∓F_c. Friction acts inside the actuator: the reported force is the motor's, the load on
the mechanism plus the friction (a leg sliding outward reports F_c + c·L̇ more than a clean one).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from msgspec.structs import replace

from tvc.config import Config
from tvc.mechanism.dynamics import Dynamics, Loads
from tvc.mechanism.spatial import Mat3, inverse3, mat_mul, mat_vec, transpose

_MM = 1e-3
_NO_THRUST = Loads(thrust=False)  # the plant adds the thrust itself: it changes at run time
_FRICTION_SWEEPS = 6  # Gauss-Seidel sweeps for the Coulomb impulses (3 legs: converged to < 1e-3 N)


MAX_LOAD_N = 10_000.0  # an input beyond this (6.7x the force limit) is a mistake, not a test: refused
MAX_VISCOUS_NSM = 1e6  # 66x the firmware's own damping


class ExtraLoadsError(ValueError):
    """An extra load that is not finite, a negative friction, or one beyond MAX_LOAD_N / MAX_VISCOUS_NSM."""


@dataclass(frozen=True)
class ExtraLoads:
    """Loads the driver's model does not know, set on the simulated plant."""

    lateral_n: tuple[float, float] = (0.0, 0.0)  # force at the duct's centre of pressure, platform i/j axes
    coulomb_n: tuple[float, float, float] = (0.0, 0.0, 0.0)  # added Coulomb friction per leg (opposes L̇)
    viscous_nsm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # added viscous friction per leg (N·s/m)

    def __post_init__(self) -> None:
        for name, values, n in (
            ("lateral_n", self.lateral_n, 2),
            ("coulomb_n", self.coulomb_n, 3),
            ("viscous_nsm", self.viscous_nsm, 3),
        ):
            if len(values) != n or not all(math.isfinite(v) for v in values):
                raise ExtraLoadsError(f"{name}: expected {n} finite numbers, got {values!r}")
        for name, values in (("coulomb_n", self.coulomb_n), ("viscous_nsm", self.viscous_nsm)):
            if any(v < 0.0 for v in values):
                raise ExtraLoadsError(f"{name}: friction must be >= 0, got {values!r}")
        for name, values, bound in (
            ("lateral_n", self.lateral_n, MAX_LOAD_N),
            ("coulomb_n", self.coulomb_n, MAX_LOAD_N),
            ("viscous_nsm", self.viscous_nsm, MAX_VISCOUS_NSM),
        ):
            if any(abs(v) > bound for v in values):
                raise ExtraLoadsError(f"{name}: at most {bound:g} in magnitude, got {values!r}")

    @property
    def has_friction(self) -> bool:
        return any(self.coulomb_n) or any(self.viscous_nsm)


@dataclass
class LegCommand:
    """What one actuator does this step."""

    force_n: float = 0.0  # explicit part of the motor force (positive pushes)
    damping_ns_m: float = 0.0  # D: force -D·L̇ computed with the new velocity
    locked: bool = False  # brake engaged or mechanism jammed


def plant_config(cfg: Config) -> Config:
    """The configuration the plant is built from: the driver's, with ``sim.mismatch`` applied to its model.

    Masses scale the weights and the translating mass; buoyancy scales the platform's and the actuators'
    (the fixed figure, or the displaced volume through the diameters); the duct's tables scale per coefficient.
    """
    m = cfg.sim.mismatch
    p, a, d = cfg.platform, cfg.actuator, cfg.duct
    volume = math.sqrt(m.buoyancy_scale)

    def scaled(table: tuple[tuple[float, ...], ...], k: float) -> tuple[tuple[float, ...], ...]:
        return tuple(tuple(v * k for v in row) for row in table)

    ip, ia = p.inertia_kgm2, a.inertia_kgm2
    return replace(
        cfg,
        platform=replace(
            p,
            weight_n=p.weight_n * m.mass_scale,
            buoyancy_n=p.buoyancy_n * m.buoyancy_scale,
            inertia_kgm2=(ip[0] * m.inertia_scale, ip[1] * m.inertia_scale, ip[2] * m.inertia_scale),
        ),
        actuator=replace(
            a,
            weight_n=a.weight_n * m.mass_scale,
            moving_mass_kg=a.moving_mass_kg * m.mass_scale,
            inertia_kgm2=(ia[0] * m.inertia_scale, ia[1] * m.inertia_scale, ia[2] * m.inertia_scale),
            buoyancy_fixed_n=a.buoyancy_fixed_n * m.buoyancy_scale,
            cylinder_diameter_mm=a.cylinder_diameter_mm * volume,
            rod_diameter_mm=a.rod_diameter_mm * volume,
        ),
        duct=replace(
            d,
            lift_coefficient=scaled(d.lift_coefficient, m.duct_lift_scale),
            drag_coefficient=scaled(d.drag_coefficient, m.duct_drag_scale),
            moment_coefficient=scaled(d.moment_coefficient, m.duct_moment_scale),
        ),
    )


def _t(A: np.ndarray) -> Mat3:
    return tuple(tuple(float(x) for x in row) for row in A)  # type: ignore[return-value]


def _solve(A: list[list[float]], b: list[float]) -> list[float]:
    """Gaussian elimination with partial pivoting, for the 1 to 3 constrained legs of a step."""
    n = len(b)
    A = [[*row[:], b[i]] for i, row in enumerate(A)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(A[r][c]))
        A[c], A[p] = A[p], A[c]
        for r in range(c + 1, n):
            f = A[r][c] / A[c][c]
            for k in range(c, n + 1):
                A[r][k] -= f * A[c][k]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (A[r][n] - sum(A[r][k] * x[k] for k in range(r + 1, n))) / A[r][r]
    return x


class Plant:
    """The integration runs in plain floats (3-vectors and 3x3 matrices): numpy's per-call cost is larger
    than the arithmetic at this size. The model terms themselves come from ``tvc.mechanism.dynamics`` (numpy)."""

    def __init__(self, cfg: Config, dyn: Dynamics | None = None) -> None:
        """``cfg``: the driver's configuration; the plant's own model is ``plant_config(cfg)`` (``sim.mismatch``)."""
        self.cfg = cfg
        self.dyn = dyn or Dynamics(plant_config(cfg))
        self.kin = self.dyn.kin
        self.dt_s = 1.0 / cfg.sim.physics_rate_hz
        self.refresh_every = max(1, round(cfg.sim.physics_rate_hz / cfg.sim.model_refresh_hz))
        margin = cfg.sim.end_stop_margin_mm
        self.stroke_m = ((cfg.limits.stroke_min_mm - margin) * _MM, (cfg.limits.stroke_max_mm + margin) * _MM)
        self.vmax_ms = cfg.sim.max_velocity_mm_s * _MM
        self._q = [float(x) for x in self.dyn.home_q()]
        self._qd: Sequence[float] = [0.0, 0.0, 0.0]
        self.t_s = 0.0
        self._forces = [0.0, 0.0, 0.0]
        self.at_end_stop = [False, False, False]
        self._locked_at_m: list[float | None] = [None, None, None]
        self._steps = 0
        self._c = np.zeros(3)
        self.extra = ExtraLoads()
        self.thrust_n = self.dyn.cfg.platform.thrust_n
        self._thrust_sign = float(self.dyn.cfg.platform.thrust_sign)
        self._refresh()
        self._legs_m = self._lengths()

    def set_thrust(self, thrust_n: float) -> None:
        """The propeller's thrust from now on (the plant's model; the driver's configuration does not change).
        Cheap (a linear term of Q_ext, its column recomputed at each model refresh): a profile may set it every step."""
        self.thrust_n = thrust_n
        self._apply_loads()

    def set_extra_loads(self, extra: ExtraLoads) -> None:
        """Lateral duct load and leg friction from now on (``ExtraLoads()``: none)."""
        self.extra = extra
        self._apply_loads()

    @property
    def q(self) -> np.ndarray:
        return np.array(self._q)

    @property
    def qd(self) -> np.ndarray:
        return np.array(self._qd)

    def _refresh(self) -> None:
        # the velocity terms are small next to the loads (|c| ~ 1 % of |Q| at 1 rad/s): every 4th refresh
        with_c = self._steps % (4 * self.refresh_every) == 0
        q = np.array(self._q)
        st = self.dyn.state(q)  # made once: for the terms, the loads' columns and the axes below
        M, Q, c, J = self.dyn.terms(q, np.array(self._qd) if with_c else np.zeros(3), _NO_THRUST, state=st)
        if with_c:
            self._c = c
        c = self._c
        self.M, self.J = _t(M), _t(J)
        self.Jinv = inverse3(self.J)
        self._J_np = J
        self.JT = transpose(self.J)
        # unit thrust along the axis at P, unit lateral forces at the duct: Q_ext is linear in (T, f_i, f_j)
        self._A_loads = self.dyn.point_forces(
            q, (("P", self._thrust_sign * st.normal), ("duct_cp", st.R[:, 0]), ("duct_cp", st.R[:, 1])), state=st
        )
        self._Q_base = Q
        self._apply_loads()
        self._leg_v_mms: list[float] | None = None
        self._K_cache: dict[tuple[float, float, float], tuple[Mat3, Mat3, Mat3]] = {}

    def _apply_loads(self) -> None:
        """Q_ext and Q_ext - c from the model's loads, the thrust and the lateral load (at the last refresh's pose)."""
        fi, fj = self.extra.lateral_n
        Q = self._Q_base + self._A_loads @ np.array((self.thrust_n, fi, fj))
        self.Q = Q
        self.Qc = [float(Q[k] - self._c[k]) for k in range(3)]
        self._holding: np.ndarray | None = None

    def _implicit(self, D: tuple[float, float, float]) -> tuple[Mat3, Mat3, Mat3]:
        """(K⁻¹, J·K⁻¹·Jᵀ, K⁻¹·Jᵀ) for the damping D; D changes rarely (brake, saturation): cached per refresh."""
        hit = self._K_cache.get(D)
        if hit is None:
            J, JT, M, dt = self.J, self.JT, self.M, self.dt_s
            K = tuple(
                tuple(
                    M[i][j] + dt * (JT[i][0] * D[0] * J[0][j] + JT[i][1] * D[1] * J[1][j] + JT[i][2] * D[2] * J[2][j])
                    for j in range(3)
                )
                for i in range(3)
            )
            Kinv = inverse3(K)  # type: ignore[arg-type]
            KinvJT = mat_mul(Kinv, JT)
            hit = self._K_cache[D] = (Kinv, mat_mul(J, KinvJT), KinvJT)
        return hit

    def _lengths(self) -> list[float]:
        L = self.kin.leg_lengths_mm(self._q[0], self._q[1], self._q[2] / _MM)
        return [L[0] * _MM, L[1] * _MM, L[2] * _MM]

    @property
    def legs_mm(self) -> np.ndarray:
        return np.array(self._legs_m) / _MM

    @property
    def leg_velocities_mms(self) -> np.ndarray:
        return np.array(mat_vec(self.J, self._qd)) / _MM

    def leg_velocities_list_mms(self) -> list[float]:
        """L̇ (mm/s) with the held J_L; computed once per step (the firmware models read it twice)."""
        if self._leg_v_mms is None:
            self._leg_v_mms = [v / _MM for v in mat_vec(self.J, self._qd)]
        return self._leg_v_mms

    @property
    def forces_n(self) -> np.ndarray:
        return np.array(self._forces)

    def holding_forces_n(self) -> np.ndarray:
        """Quasi-static actuator forces at the current pose (what a brake holds); computed once per refresh."""
        if self._holding is None:
            self._holding = -np.linalg.solve(self._J_np.T, self.Q)
        return self._holding

    def _coulomb(self, legs: list[LegCommand], v_free: Sequence[float], A: Mat3) -> list[float]:
        """The Coulomb friction forces of this step (on the mechanism, N): each |f_i| ≤ F_c,i, as much as
        stops leg i (v_i = 0) if that is enough, else ∓F_c,i against its motion. A = J·K⁻¹·Jᵀ couples the legs."""
        dt = self.dt_s
        fc = self.extra.coulomb_n
        active = [i for i in range(3) if fc[i] > 0.0 and not legs[i].locked]
        f = [0.0, 0.0, 0.0]
        for _ in range(_FRICTION_SWEEPS if len(active) > 1 else 1):
            for i in active:
                v_i = v_free[i] + dt * sum(A[i][j] * f[j] for j in range(3) if j != i)
                f[i] = min(fc[i], max(-fc[i], -v_i / (dt * A[i][i])))
        return f

    def step(self, legs: list[LegCommand]) -> None:
        dt = self.dt_s
        Dm = (
            0.0 if legs[0].locked else legs[0].damping_ns_m,
            0.0 if legs[1].locked else legs[1].damping_ns_m,
            0.0 if legs[2].locked else legs[2].damping_ns_m,
        )
        extra = self.extra
        friction = extra.has_friction
        if friction:
            cv = extra.viscous_nsm
            D = (
                0.0 if legs[0].locked else Dm[0] + cv[0],
                0.0 if legs[1].locked else Dm[1] + cv[1],
                0.0 if legs[2].locked else Dm[2] + cv[2],
            )
        else:
            D = Dm
        Fe = [0.0 if c.locked else c.force_n for c in legs]
        Kinv, A_full, KinvJT = self._implicit(D)
        JtF = mat_vec(self.JT, Fe)
        Mqd = mat_vec(self.M, self._qd)
        r = [Mqd[k] + dt * (JtF[k] + self.Qc[k]) for k in range(3)]
        qd: Sequence[float] = mat_vec(Kinv, r)
        v_free = mat_vec(self.J, qd)
        coulomb = [0.0, 0.0, 0.0]
        if friction and any(extra.coulomb_n):
            coulomb = self._coulomb(legs, v_free, A_full)
            dq = mat_vec(KinvJT, coulomb)
            qd = [qd[k] + dt * dq[k] for k in range(3)]
            v_free = mat_vec(self.J, qd)
        L = self._legs_m
        lo, hi = self.stroke_m
        targets: dict[int, float] = {}
        ends = [False, False, False]
        for i, c in enumerate(legs):
            if c.locked:
                targets[i] = 0.0
            elif (L[i] <= lo and v_free[i] < 0.0) or (L[i] >= hi and v_free[i] > 0.0):
                targets[i] = 0.0
                ends[i] = True
            elif abs(v_free[i]) > self.vmax_ms:
                targets[i] = self.vmax_ms if v_free[i] > 0 else -self.vmax_ms
        lam = [0.0, 0.0, 0.0]
        if targets:
            S = sorted(targets)
            x = _solve([[A_full[i][j] for j in S] for i in S], [targets[i] - v_free[i] for i in S])
            for i, xi in zip(S, x):
                lam[i] = xi / dt
            dq = mat_vec(KinvJT, lam)
            qd = [qd[k] + dt * dq[k] for k in range(3)]
        self._qd = qd
        self._leg_v_mms = None
        v = mat_vec(self.J, qd)
        # the motor's force (what the actuator reports): the mechanism gets it less the friction inside the actuator
        self._forces = [Fe[i] - Dm[i] * v[i] + lam[i] for i in range(3)]
        for i, c in enumerate(legs):
            if not c.locked:
                self._locked_at_m[i] = None
            elif self._locked_at_m[i] is None:
                self._locked_at_m[i] = L[i]
        self._q = [self._q[k] + dt * qd[k] for k in range(3)]
        self._legs_m = self._lengths()
        # position correction: end stops, and locked legs exactly where they locked (J is held between refreshes)
        want = [min(hi, max(lo, x)) for x in self._legs_m]
        for i, at in enumerate(self._locked_at_m):
            if at is not None:
                want[i] = at
        fix = [want[i] - self._legs_m[i] for i in range(3)]
        if max(abs(f) for f in fix) > 1e-12:
            dq = mat_vec(self.Jinv, fix)
            self._q = [self._q[k] + dq[k] for k in range(3)]
            self._legs_m = self._lengths()
            ends = [e or (f != 0.0 and self._locked_at_m[i] is None) for i, (e, f) in enumerate(zip(ends, fix))]
        self.at_end_stop = ends
        self.t_s += dt
        self._steps += 1
        if self._steps % self.refresh_every == 0:
            self._refresh()
