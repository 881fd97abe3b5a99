"""Thrust and lateral-load estimation from the measured actuator forces, pure (issue 16.3, first part).

The equations of motion (tvc.mechanism.dynamics), with the loads the model knows (gravity, buoyancy, the
duct at the configured flow speed) and three unknowns x = (T, f_i, f_j):

    J_Lᵀ·F + Q_known(q) + A(q)·x = M(q)·q̈ + c(q, q̇)

T: the propeller thrust along the axis (positive as ``platform.thrust_sign`` points it); f_i, f_j: a lateral
force at the duct's centre of pressure along the platform's i and j axes — what the duct model does not
explain (a rope, weed, a wrong duct table). A's columns are the generalized forces of a unit thrust at P
and of unit lateral forces at the duct. Three equations, three unknowns; A is well conditioned (thrust is
mostly h, the lateral forces mostly α and β).

q, q̇, q̈ and F come from a quadratic least-squares fit over a sliding window of samples (FK pose, measured
forces), evaluated at the window's centre (Savitzky-Golay): the estimate is ``window_s``/2 old. Its
uncertainty is the force fit's residual, through the centre value's variance and A⁻¹·J_Lᵀ (the pose's
noise, 0.002 mm, is left out). The model costs about 0.7 ms an estimate: it runs at ``rate_hz`` (50 Hz), not
in the tick.

A tare (``zero_from``) takes what the model cannot explain while the loads are known (at rest in the water,
the propeller stopped: thrust 0, no lateral load) as a zero of the force readings: from then on each
measured force is read less its offset. It removes the sensors' bias and, at the tare's pose, the weight and
buoyancy the configuration gets wrong, which along the thrust axis cannot be told from thrust.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from tvc.config import Config
from tvc.mechanism.dynamics import Dynamics, Loads
from tvc.units import NS_PER_S


@dataclass(frozen=True)
class LoadEstimate:
    stamp_ns: int  # the time the estimate is for (the window's centre)
    thrust_n: float
    lateral_n: tuple[float, float]  # at the duct's centre of pressure, along the platform's i and j axes
    thrust_sigma_n: float
    lateral_sigma_n: tuple[float, float]
    force_residual_n: float  # RMS of the measured forces about their fit in the window
    measured_n: tuple[float, float, float]  # the legs' forces, the fit's value at the window's centre
    predicted_n: tuple[float, float, float]  # what the model predicts with the estimated thrust and no lateral load
    leg_rate_mm_s: tuple[float, float, float]  # L̇ at the window's centre
    # how the lateral estimate moves per N of force on each leg that the model does not explain (friction,
    # a bias): column i is (∂f_i, ∂f_j)/∂F_i, so measured - predicted = the lateral estimate through these
    lateral_per_leg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    thrust_per_leg: tuple[float, float, float]  # the same for the thrust estimate
    tilt_rad: tuple[float, float]  # (α, β) at the window's centre
    accel_rad_s2: float  # |(α̈, β̈)| there: inertia forces, which a wrong inertia model gets wrong
    # A⁻¹·M·q̈: how (T, f_i, f_j) move for a mass and inertia 100 % heavier than the model's (the estimate is off by
    # −ε times this for a plant ε heavier): the detector's nuisance for a wrong inertia in motion (issue 25)
    inertia_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # how long before the window's last sample the last late interval between two samples ended (a late tick, samples
    # dropped on the way to the monitor's process; ``LATE_PERIODS``): less than the window, the window holds it
    since_late_ns: int = 2**62


LATE_PERIODS = 1.8  # an interval between two samples longer than this many of the loop's periods is late (2: a tick missed)


class LoadEstimator:
    def __init__(self, cfg: Config, window_s: float = 0.1, rate_hz: float = 50.0) -> None:
        self.cfg = cfg
        self.dyn = Dynamics(cfg)
        self.window_ns = int(window_s * NS_PER_S)
        self.period_ns = int(NS_PER_S / rate_hz)
        self.samples: deque[tuple[int, float, float, float, float, float, float]] = deque()
        self.next_ns: int | None = None
        self._known = Loads(thrust=False)
        self.force_zero_n = np.zeros(3)  # subtracted from every measured force: the tare (``zero_from``)
        self.late_ns = int(LATE_PERIODS * NS_PER_S / cfg.control.rate_hz)
        self._late_end_ns = -(2**62)  # the last sample that came a late interval after the one before

    def add(
        self, stamp_ns: int, alpha_rad: float, beta_rad: float, h_mm: float, forces_n: tuple[float, float, float]
    ) -> LoadEstimate | None:
        """One sample (the FK pose and the three measured forces); an estimate every 1/``rate_hz``."""
        return self.estimate() if self.push(stamp_ns, alpha_rad, beta_rad, h_mm, forces_n) else None

    def push(self, stamp_ns: int, alpha_rad: float, beta_rad: float, h_mm: float, forces_n: tuple[float, float, float]) -> bool:
        """One sample (a few µs); True when an estimate is due (``estimate`` then makes it, about 0.7 ms)."""
        if not all(math.isfinite(x) for x in (alpha_rad, beta_rad, h_mm, *forces_n)):
            return False
        if self.samples and stamp_ns - self.samples[-1][0] > self.late_ns:
            self._late_end_ns = stamp_ns
        self.samples.append((stamp_ns, alpha_rad, beta_rad, h_mm * 1e-3, *forces_n))
        while self.samples and self.samples[0][0] < stamp_ns - self.window_ns:
            self.samples.popleft()
        if self.next_ns is None:
            self.next_ns = stamp_ns + self.window_ns
        if stamp_ns < self.next_ns or len(self.samples) < 8:
            return False
        # on a fixed grid: a tick that comes a little late does not delay the ones after it (from the tick's time, a
        # jitter of a fraction of a tick made 43.5-44 estimates a second of 50); far behind, it starts again from now
        self.next_ns += self.period_ns
        if self.next_ns <= stamp_ns:
            self.next_ns = stamp_ns + self.period_ns
        return True

    def reset(self) -> None:
        """Forget the window (the pose or the forces are not the platform's: a fault, disabled)."""
        self.samples.clear()
        self.next_ns = None

    def estimate(self) -> LoadEstimate:
        data = np.array(self.samples)
        n = len(data)
        centre_ns = data[:, 0].sum() / n  # the stamps' mean (``np.mean``'s floats, without its overhead)
        t = (data[:, 0] - centre_ns) / NS_PER_S
        V = np.empty((n, 3))
        V[:, 0], V[:, 1], V[:, 2] = 1.0, t, t * t
        coef, *_ = np.linalg.lstsq(V, data[:, 1:], rcond=None)
        q, qd, qdd = coef[0, :3], coef[1, :3], 2.0 * coef[2, :3]
        forces = coef[0, 3:] - self.force_zero_n
        fit = V @ coef[:, 3:]
        dof = max(1, n - 3)
        sigma_f = float(np.sqrt(((data[:, 4:] - fit) ** 2).sum() / (3 * dof)))
        centre_var = float(np.linalg.inv(V.T @ V)[0, 0])  # the variance of the fit's value at t = 0, per σ²
        st = self.dyn.state(q)  # the model's state at q, made once for its terms and the unknowns' columns
        M, Q, c, J_L = self.dyn.terms(q, qd, self._known, state=st)
        p = self.cfg.platform
        columns = (("P", p.thrust_sign * st.normal), ("duct_cp", st.R[:, 0]), ("duct_cp", st.R[:, 1]))
        A = self.dyn.point_forces(q, columns, state=st)
        inertia = M @ qdd
        rhs = inertia + c - J_L.T @ forces - Q
        x = np.linalg.solve(A, rhs)
        ix = np.linalg.solve(A, inertia)
        G = np.linalg.solve(A, J_L.T)  # x changes by -G·δF for a force error δF
        cov = (sigma_f * sigma_f * centre_var) * (G @ G.T)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))  # np.clip(…, 0.0, None), without its cost
        predicted = np.linalg.solve(J_L.T, M @ qdd + c - Q - A[:, 0] * x[0])
        rate = J_L @ qd * 1e3
        return LoadEstimate(
            int(centre_ns),
            float(x[0]),
            (float(x[1]), float(x[2])),
            float(sd[0]),
            (float(sd[1]), float(sd[2])),
            sigma_f,
            (float(forces[0]), float(forces[1]), float(forces[2])),
            (float(predicted[0]), float(predicted[1]), float(predicted[2])),
            (float(rate[0]), float(rate[1]), float(rate[2])),
            ((float(-G[1, 0]), float(-G[2, 0])), (float(-G[1, 1]), float(-G[2, 1])), (float(-G[1, 2]), float(-G[2, 2]))),
            (float(-G[0, 0]), float(-G[0, 1]), float(-G[0, 2])),
            (float(q[0]), float(q[1])),
            float(math.hypot(qdd[0], qdd[1])),
            (float(ix[0]), float(ix[1]), float(ix[2])),
            int(data[-1, 0]) - self._late_end_ns,
        )

    def zero_from(self, estimates: list[LoadEstimate], thrust_n: float = 0.0) -> tuple[float, float, float]:
        """The tare: estimates made while the thrust was ``thrust_n`` and no lateral load acted. The force change
        δF that makes each of them read exactly that is averaged, and the readings are read that much higher from
        now on (``force_zero_n`` lowered by it); returns the new offsets. Reading each force δF higher moves an
        estimate x by H·δF (H: the estimate's per-leg columns)."""
        if not estimates:
            raise ValueError("a tare needs at least one estimate")
        deltas = []
        for e in estimates:
            H = np.array([e.thrust_per_leg, [c[0] for c in e.lateral_per_leg], [c[1] for c in e.lateral_per_leg]])
            x = np.array([e.thrust_n, *e.lateral_n])
            deltas.append(np.linalg.solve(H, np.array([thrust_n, 0.0, 0.0]) - x))
        self.force_zero_n = self.force_zero_n - np.mean(deltas, axis=0)
        return (float(self.force_zero_n[0]), float(self.force_zero_n[1]), float(self.force_zero_n[2]))
