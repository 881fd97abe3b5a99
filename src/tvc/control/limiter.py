"""The setpoint limiter, pure: reachable set, tilt rate and acceleration.

Every tick the wanted tilt is clamped into the reachable set along its own direction, then approached
with at most ``rate_max`` and ``accel_max`` per axis (braking early, so it does not overshoot), and the
result is clamped into the reachable set again (the straight path between two reachable tilts can leave
a set that is not convex). The output therefore never leaves the set and never steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvc.frozen import quick_init
from tvc.mechanism.workspace import Workspace


@quick_init
@dataclass(frozen=True)
class Limited:
    alpha_rad: float
    beta_rad: float
    alpha_rate_rads: float
    beta_rate_rads: float
    at_limit: bool  # the wanted tilt was outside the reachable set
    rate_limited: bool


def _axis(x: float, v: float, target: float, dt: float, v_max: float, a_max: float) -> tuple[float, float, bool]:
    err = target - x
    adt2 = a_max * dt * dt
    if abs(err) <= adt2:
        v_des = err / dt
    else:
        # the fastest speed that still stops on the target in whole ticks, braking by a·dt each:
        # v = n·a·dt covers a·dt²·n(n+1)/2 before it stops (the continuous √(2·a·err) overshoots by about v·dt/2)
        n = 0.5 * (math.sqrt(1.0 + 8.0 * abs(err) / adt2) - 1.0)
        v_des = math.copysign(min(v_max, n * a_max * dt), err)
    dv = max(-a_max * dt, min(a_max * dt, v_des - v))
    v_new = max(-v_max, min(v_max, v + dv))
    limited = abs(v_new - err / dt) > 1e-12
    return x + v_new * dt, v_new, limited


class TiltLimiter:
    def __init__(self, workspace: Workspace, rate_max_rads: float, accel_max_rads2: float) -> None:
        self.ws = workspace
        self.rate_max = rate_max_rads
        self.accel_max = accel_max_rads2
        self.alpha = self.beta = 0.0
        self.v_alpha = self.v_beta = 0.0

    def reset(self, alpha_rad: float, beta_rad: float) -> None:
        """Restart from a measured tilt, at rest (never from a stale command)."""
        c = self.ws.clamp(alpha_rad, beta_rad)
        self.alpha, self.beta = c.alpha_rad, c.beta_rad
        self.v_alpha = self.v_beta = 0.0

    def _inside_approx(self, alpha_rad: float, beta_rad: float) -> tuple[float, float]:
        """The clamp into the set by its tabulated boundary alone (no root search): close enough for a prediction."""
        rho = math.hypot(alpha_rad, beta_rad)
        if rho == 0.0:
            return alpha_rad, beta_rad
        rmax = self.ws.max_tilt(math.atan2(beta_rad, alpha_rad))
        return (alpha_rad, beta_rad) if rho <= rmax else (alpha_rad * rmax / rho, beta_rad * rmax / rho)

    def peek(self, alpha_rad: float, beta_rad: float, dt_s: float) -> Limited:
        """The next tick's output for the wanted tilt, without taking the step (the feedforward's look ahead at the
        coming period's speed and acceleration). The reachable set is the tabulated boundary here: a prediction."""
        wa, wb = self._inside_approx(alpha_rad, beta_rad)
        a, va, la = _axis(self.alpha, self.v_alpha, wa, dt_s, self.rate_max, self.accel_max)
        b, vb, lb = _axis(self.beta, self.v_beta, wb, dt_s, self.rate_max, self.accel_max)
        ia, ib = self._inside_approx(a, b)
        if (ia, ib) != (a, b):
            va, vb = (ia - self.alpha) / dt_s, (ib - self.beta) / dt_s
        return Limited(ia, ib, va, vb, (wa, wb) != (alpha_rad, beta_rad), la or lb)

    def update(self, alpha_rad: float, beta_rad: float, dt_s: float) -> Limited:
        want = self.ws.clamp(alpha_rad, beta_rad)
        a, va, la = _axis(self.alpha, self.v_alpha, want.alpha_rad, dt_s, self.rate_max, self.accel_max)
        b, vb, lb = _axis(self.beta, self.v_beta, want.beta_rad, dt_s, self.rate_max, self.accel_max)
        inside = self.ws.clamp(a, b)
        if inside.clamped:
            va, vb = (inside.alpha_rad - self.alpha) / dt_s, (inside.beta_rad - self.beta) / dt_s
            a, b = inside.alpha_rad, inside.beta_rad
        self.alpha, self.beta, self.v_alpha, self.v_beta = a, b, va, vb
        return Limited(a, b, va, vb, want.clamped, la or lb)
