"""Load feedforward, pure: the model's leg forces along the limited trajectory, as length-target offsets.

The actuators' firmware (the paper's PID, firmware_sim/firmware.py) drives each leg with

    F = Kp·e + Ki·∫e dt − Kd·L̇,        e = target − reading                              (1)

so it needs an error to carry a change of load, and its integral (Ki/Kp = 0.67/s) takes seconds to
take it over; the damping −Kd·L̇ alone costs Kd·L̇ = 900 N at 60 mm/s. If the leg is to follow the
trajectory r(t) exactly (reading = r) while pushing the force F_pred that the model predicts for it,
the target must be r + δ with

    Kp·δ + Ki·∫δ dt = F_pred + Kd·ṙ − F₀ =: G                                              (2)

(F₀: the load the firmware's integral already carries when the loop starts; its ENABLE is bumpless, so
F₀ is the static load at that pose). Solved for δ with the driver's copy S of the integral of δ:

    δ = (G − Ki·S) / Kp,      S ← S + δ·dt                                                 (3)

A change of load is carried by the proportional term at once (δ = ΔG/Kp) and handed over to the
firmware's integral as that grows (δ decays with Kp/Ki); a constant load leaves δ → 0, so the steady
state is the firmware's own. F_pred = statics (gravity, buoyancy, thrust, duct at the configured flow
speed) plus inertia J_L⁻ᵀ·M·q̈, both from ``tvc.mechanism.dynamics``, tabulated once over the tilt plane
(bilinear per tick: the model itself costs 0.2-0.5 ms a call); the velocity terms (≤ 4 N at 1 rad/s)
are left out. The target is held for a period: it leads the trajectory by ṙ·(dt/2 + ``lead_s``), so it
stands for the middle of that period (``lead_s``, 0 by default, adds to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tvc.config import ActuatorConfig, Config
from tvc.control.status import GainsSource
from tvc.frozen import quick_init
from tvc.mechanism.dynamics import Dynamics

_MM = 1e-3
_SPAN_DEG = 22.0  # the table covers |α|, |β| ≤ this (the reachable set ends near 20°); clamped beyond
_STEP_DEG = 1.0
GAIN_BAND = 10.0  # a gain read from an actuator is adopted within this factor of the configured one
_N = 15  # per node: statics (3), inertia map J_L⁻ᵀ·M[:, :2] (3x2), leg Jacobian J_L[:, :2] (3x2)


@dataclass(frozen=True)
class ActuatorGains:
    """One actuator's loop gains in the firmware's units (N/m, N/(m·s), N·s/m) and where they came from."""

    kp: float
    ki: float
    kd: float
    source: GainsSource  # read (ParamRead at start) or configured (the fallback)

    @staticmethod
    def configured(a: ActuatorConfig) -> ActuatorGains:
        return ActuatorGains(a.pid_p, a.pid_i, a.pid_d, GainsSource.CONFIGURED)

    def plausible(self, index: int, value: float) -> bool:
        """Whether ``value`` can be gain ``index`` (0 Kp, 1 Ki, 2 Kd) of an actuator configured with these gains:
        finite and within ``GAIN_BAND`` of the configured one (Kd from 0 when it is configured 0). A forged or
        corrupt answer (NaN, 1e-45 N/m) would otherwise make the offsets G/Kp fill the stroke."""
        configured = (self.kp, self.ki, self.kd)[index]
        if not math.isfinite(value):
            return False
        if configured == 0.0:
            return index == 2 and 0.0 <= value <= GAIN_BAND
        return configured / GAIN_BAND <= value <= configured * GAIN_BAND


@quick_init
@dataclass(frozen=True)
class LegLoads:
    """The model at one point of the trajectory, per leg: force (N) and speed (m/s)."""

    force_n: tuple[float, float, float]
    speed_ms: tuple[float, float, float]


class LoadTable:
    """Statics, the inertia map and the leg Jacobian over a grid of (α, β), bilinear in between."""

    def __init__(self, cfg: Config) -> None:
        dyn = Dynamics(cfg)
        h = float(dyn.home_q()[2])
        self.n = round(2 * _SPAN_DEG / _STEP_DEG) + 1
        self.lo = -math.radians(_SPAN_DEG)
        self.step = math.radians(_STEP_DEG)
        zero = np.zeros(3)
        rows: list[list[tuple[float, ...]]] = []
        for i in range(self.n):
            row = []
            for j in range(self.n):
                q = np.array([self.lo + i * self.step, self.lo + j * self.step, h])
                M, Q, _, J = dyn.terms(q, zero)
                JTinv = np.linalg.inv(J.T)
                node = np.concatenate([-JTinv @ Q, (JTinv @ M[:, :2]).ravel(), J[:, :2].ravel()])
                row.append(tuple(float(x) for x in node))
            rows.append(row)
        self.rows = rows

    def node(self, alpha_rad: float, beta_rad: float) -> list[float]:
        """The 15 tabulated values at (α, β): plain floats (numpy costs more than the arithmetic here)."""
        top = self.n - 1 - 1e-9
        x = min(max((alpha_rad - self.lo) / self.step, 0.0), top)
        y = min(max((beta_rad - self.lo) / self.step, 0.0), top)
        i, j = int(x), int(y)
        fx, fy = x - i, y - j
        a, b = self.rows[i][j], self.rows[i][j + 1]
        c, d = self.rows[i + 1][j], self.rows[i + 1][j + 1]
        w00, w01, w10, w11 = (1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy
        return [w00 * p + w01 * q + w10 * r + w11 * t for p, q, r, t in zip(a, b, c, d)]

    def loads(
        self, alpha_rad: float, beta_rad: float, rates_rads: tuple[float, float], accel_rads2: tuple[float, float]
    ) -> LegLoads:
        f0, f1, f2, m0a, m0b, m1a, m1b, m2a, m2b, j0a, j0b, j1a, j1b, j2a, j2b = self.node(alpha_rad, beta_rad)
        da, db = accel_rads2
        ra, rb = rates_rads
        return LegLoads(
            (f0 + m0a * da + m0b * db, f1 + m1a * da + m1b * db, f2 + m2a * da + m2b * db),
            (j0a * ra + j0b * rb, j1a * ra + j1b * rb, j2a * ra + j2b * rb),
        )


_TABLES: dict[tuple[object, ...], LoadTable] = {}


def load_table(cfg: Config) -> LoadTable:
    """The table for the model parts of ``cfg``, built once per process for each model (about 0.3 s)."""
    key = (cfg.geometry, cfg.environment, cfg.platform, cfg.actuator, cfg.duct)
    table = _TABLES.get(key)
    if table is None:
        if len(_TABLES) >= 8:
            _TABLES.pop(next(iter(_TABLES)))
        table = _TABLES[key] = LoadTable(cfg)
    return table


@quick_init
@dataclass(frozen=True)
class FeedforwardOutput:
    offsets_mm: tuple[float, float, float]  # added to the kinematic length targets
    force_pred_n: tuple[float, float, float]  # the model's force for each leg (statics + inertia)
    accel_rads2: tuple[float, float]


class LoadFeedforward:
    """Equations (2)-(3) of the module docstring, one leg each, fed with the limited trajectory.

    The offsets are bounded (``offset_max_mm``) and change by at most ``step_max_mm`` a tick (a force step of
    Kp·step); the speed the model is fed changes by at most ``accel_max``·dt a tick, so a kink of the path
    (the reachable set's clamp) does not step the damping term. What is cut is what the firmware does not
    integrate: S follows the offsets sent.
    """

    def __init__(
        self,
        table: LoadTable,
        gains: tuple[ActuatorGains, ActuatorGains, ActuatorGains],
        lead_s: float,
        accel_max_rads2: float,
        offset_max_mm: float,
        step_max_mm: float,
    ) -> None:
        self.table = table
        self.gains = gains
        self.lead_s = lead_s
        self.accel_max = accel_max_rads2
        self.offset_max_mm = offset_max_mm
        self.step_max_mm = step_max_mm
        self.integral_ms = [0.0, 0.0, 0.0]  # S: ∫δ dt, m·s
        self.base_n = [0.0, 0.0, 0.0]  # F₀
        self._speed = (0.0, 0.0)
        self._sent = (0.0, 0.0, 0.0)

    def reset(self, alpha_rad: float, beta_rad: float) -> None:
        """The loop starts at rest at (α, β): the firmware's integral carries the static load there (F₀)."""
        self.base_n = list(self.table.loads(alpha_rad, beta_rad, (0.0, 0.0), (0.0, 0.0)).force_n)
        self.integral_ms = [0.0, 0.0, 0.0]
        self._speed = (0.0, 0.0)
        self._sent = (0.0, 0.0, 0.0)

    def set_gains(self, gains: tuple[ActuatorGains, ActuatorGains, ActuatorGains]) -> None:
        """New gains between two ticks: the force the firmware's integral carries (Ki·S) is kept."""
        for i, (old, new) in enumerate(zip(self.gains, gains)):
            self.integral_ms[i] = self.integral_ms[i] * old.ki / new.ki if new.ki > 0 else 0.0
        self.gains = gains

    def update(self, alpha_rad: float, beta_rad: float, next_rates_rads: tuple[float, float], dt_s: float) -> FeedforwardOutput:
        """The offsets for the target held from now to the next tick: the trajectory is at (α, β) now and takes
        its next step at ``next_rates_rads`` (the limiter's peek), so speed and acceleration are the coming period's."""
        step = self.accel_max * dt_s
        s0, s1 = self._speed
        speed = (
            s0 + max(-step, min(step, next_rates_rads[0] - s0)),
            s1 + max(-step, min(step, next_rates_rads[1] - s1)),
        )
        acc = ((speed[0] - s0) / dt_s, (speed[1] - s1) / dt_s)
        self._speed = speed
        loads = self.table.loads(alpha_rad, beta_rad, speed, acc)
        offsets = [0.0, 0.0, 0.0]
        lead_s = 0.5 * dt_s + self.lead_s
        m, dm = self.offset_max_mm, self.step_max_mm
        for i, g in enumerate(self.gains):
            if g.kp <= 0.0:
                continue  # no proportional term: nothing to carry the load with
            demand = loads.force_n[i] + g.kd * loads.speed_ms[i] - self.base_n[i]
            delta_m = (demand - g.ki * self.integral_ms[i]) / g.kp
            wanted = (delta_m + loads.speed_ms[i] * lead_s) / _MM
            sent = max(-m, min(m, self._sent[i] + max(-dm, min(dm, wanted - self._sent[i]))))
            self.integral_ms[i] += (delta_m + (sent - wanted) * _MM) * dt_s
            offsets[i] = sent
        self._sent = (offsets[0], offsets[1], offsets[2])
        return FeedforwardOutput(self._sent, loads.force_n, acc)

    def delivered(self, sent_mm: tuple[float, float, float], wanted_mm: tuple[float, float, float], dt_s: float) -> None:
        """The stroke cut this tick's offsets: the integral follows what was sent, not what was wanted."""
        for i in range(3):
            self.integral_ms[i] += (sent_mm[i] - wanted_mm[i]) * _MM * dt_s
        self._sent = sent_mm
