"""The 3-RPS mechanism as the actuators feel it: forward dynamics of tvc.dynamics, fixed step. Pure.

Each step integrates M(q)·q̈ = J_Lᵀ·F + Q_ext(q) - c(q, q̇) with the actuators' forces
F = F_explicit - D·L̇ (the damping part implicit, so the stiff actuator loop stays stable at 1 kHz),
then applies velocity constraints in leg space: a braked or jammed leg does not move, a leg at a
mechanical end stop (``sim.end_stop_margin_mm`` beyond the stroke) does not move further out, no leg moves faster than the actuator's speed limit. The constraint
impulses are the forces the brake, the jam or the end stop carry. M, Q_ext, c and J_L are recomputed at
``sim.model_refresh_hz`` and held in between (they change little in a few milliseconds); the leg
lengths come from the exact inverse kinematics every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tvc.config import Config
from tvc.dynamics import Dynamics

_MM = 1e-3


@dataclass
class LegCommand:
    """What one actuator does this step."""

    force_n: float = 0.0  # explicit part of the motor force (positive pushes)
    damping_ns_m: float = 0.0  # D: force -D·L̇ computed with the new velocity
    locked: bool = False  # brake engaged or mechanism jammed


class Plant:
    def __init__(self, cfg: Config, dyn: Dynamics | None = None) -> None:
        self.cfg = cfg
        self.dyn = dyn or Dynamics(cfg)
        self.kin = self.dyn.kin
        self.dt_s = 1.0 / cfg.sim.physics_rate_hz
        self.refresh_every = max(1, round(cfg.sim.physics_rate_hz / cfg.sim.model_refresh_hz))
        margin = cfg.sim.end_stop_margin_mm
        self.stroke_m = ((cfg.limits.stroke_min_mm - margin) * _MM, (cfg.limits.stroke_max_mm + margin) * _MM)
        self.vmax_ms = cfg.sim.max_velocity_mm_s * _MM
        self.q = self.dyn.home_q()
        self.qd = np.zeros(3)
        self.t_s = 0.0
        self.forces_n = np.zeros(3)
        self.at_end_stop = [False, False, False]
        self._locked_at_m: list[float | None] = [None, None, None]
        self._steps = 0
        self._refresh()
        self._legs_m = self._lengths()

    def _refresh(self) -> None:
        self.M, self.Q, self.c, self.J = self.dyn.terms(self.q, self.qd)
        self.Jinv = np.linalg.inv(self.J)
        self._K_cache: dict[tuple[float, float, float], tuple[np.ndarray, np.ndarray]] = {}

    def _implicit(self, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K⁻¹, J·K⁻¹·Jᵀ) for the damping D; D changes rarely (brake, saturation), so it is cached per refresh."""
        key = (float(D[0]), float(D[1]), float(D[2]))
        hit = self._K_cache.get(key)
        if hit is None:
            Kinv = np.linalg.inv(self.M + self.dt_s * (self.J.T * D) @ self.J)
            hit = self._K_cache[key] = (Kinv, self.J @ Kinv @ self.J.T)
        return hit

    def _lengths(self) -> np.ndarray:
        return np.array(self.kin.legs(float(self.q[0]), float(self.q[1]), float(self.q[2]) / _MM)) * _MM

    @property
    def legs_mm(self) -> np.ndarray:
        return self._legs_m / _MM

    @property
    def leg_velocities_mms(self) -> np.ndarray:
        return (self.J @ self.qd) / _MM

    def holding_forces_n(self) -> np.ndarray:
        """Quasi-static actuator forces at the current pose (what a brake holds)."""
        return -np.linalg.solve(self.J.T, self.Q)

    def step(self, legs: list[LegCommand]) -> None:
        dt = self.dt_s
        J, M = self.J, self.M
        D = np.array([0.0 if c.locked else c.damping_ns_m for c in legs])
        Fe = np.array([0.0 if c.locked else c.force_n for c in legs])
        Kinv, A_full = self._implicit(D)
        r = M @ self.qd + dt * (J.T @ Fe + self.Q - self.c)
        qd_free = Kinv @ r
        v_free = J @ qd_free
        L = self._legs_m
        targets: dict[int, float] = {}
        ends = [False, False, False]
        for i, c in enumerate(legs):
            if c.locked:
                targets[i] = 0.0
            elif L[i] <= self.stroke_m[0] and v_free[i] < 0.0 or L[i] >= self.stroke_m[1] and v_free[i] > 0.0:
                targets[i] = 0.0
                ends[i] = True
            elif abs(v_free[i]) > self.vmax_ms:
                targets[i] = float(np.copysign(self.vmax_ms, v_free[i]))
        lam = np.zeros(3)
        if targets:
            S = sorted(targets)
            A = A_full[np.ix_(S, S)]
            want = np.array([targets[i] for i in S])
            lam[S] = np.linalg.solve(A, want - v_free[S]) / dt
            self.qd = qd_free + dt * Kinv @ (J.T @ lam)
        else:
            self.qd = qd_free
        v = J @ self.qd
        self.forces_n = Fe - D * v + lam
        for i, c in enumerate(legs):
            if not c.locked:
                self._locked_at_m[i] = None
            elif self._locked_at_m[i] is None:
                self._locked_at_m[i] = float(L[i])
        self.q = self.q + dt * self.qd
        self._legs_m = self._lengths()
        # position correction: end stops, and locked legs exactly where they locked (J is held between refreshes)
        want = np.clip(self._legs_m, *self.stroke_m)
        for i, at in enumerate(self._locked_at_m):
            if at is not None:
                want[i] = at
        fix = want - self._legs_m
        if np.any(np.abs(fix) > 1e-12):
            self.q = self.q + self.Jinv @ fix
            self._legs_m = self._lengths()
            ends = [e or (f != 0.0 and self._locked_at_m[i] is None) for i, (e, f) in enumerate(zip(ends, fix))]
        self.at_end_stop = ends
        self.t_s += dt
        self._steps += 1
        if self._steps % self.refresh_every == 0:
            self._refresh()
