"""The driver's control core and the simulated actuators in one process, in virtual time (``tvc analyze``, 16.7).

No threads, no clock, no bus: ``Driver.step`` and the simulator in virtual time (``tvc.tools.virtual_time``),
as ``tvc run --with-sim`` does in real time. What the plant does is recorded at every tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from msgspec.structs import replace

from tvc.config import Config
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import ServiceState
from tvc.errors import TvcError
from tvc.mechanism.dynamics import Dynamics
from tvc.tools.virtual_time import VirtualLoop
from tvc.units import NS_PER_S


class ClosedLoopError(TvcError):
    """The driver did not become ACTIVE, or left it during the run."""


@dataclass(frozen=True)
class ClosedLoopRun:
    """One run, sampled at every control tick from the trajectory's start (arrays of n rows)."""

    t_s: np.ndarray  # (n,)
    setpoint_rad: np.ndarray  # (n, 2) α, β asked
    reachable_rad: np.ndarray  # (n, 2) the asked tilt clamped to the driver's reach (what it aims for)
    reference_mm: np.ndarray  # (n, 3) the legs' lengths at the reachable tilt (inverse kinematics)
    legs_mm: np.ndarray  # (n, 3) the plant's true leg lengths
    forces_n: np.ndarray  # (n, 3) the actuators' forces
    q: np.ndarray  # (n, 3) the plant's α, β (rad), h (m)
    qd: np.ndarray  # (n, 3)


def run_closed_loop(
    cfg: Config,
    tilt_rad: Callable[[float], tuple[float, float]],
    duration_s: float,
    settle_s: float = 1.0,
    active_timeout_s: float = 3.0,
) -> ClosedLoopRun:
    """Bring the driver to ACTIVE at neutral, hold ``settle_s``, then fly ``tilt_rad(t)`` for ``duration_s``."""
    loop = VirtualLoop(cfg)
    sim, core, period_ns = loop.sim, loop.driver.core, loop.period_ns

    def neutral() -> Setpoint:
        return Setpoint(SetpointMode.ANGLE, loop.now_ns, "analyze", 0.0, 0.0)

    for _ in range(round(active_timeout_s * cfg.control.rate_hz)):
        loop.tick(None)
        if core.state == ServiceState.ACTIVE:
            break
    else:
        raise ClosedLoopError(f"the driver did not become ACTIVE within {active_timeout_s:g} s: {core.state.value}")
    for _ in range(round(settle_s * cfg.control.rate_hz)):
        loop.tick(neutral())
    start_ns = loop.now_ns
    rows: list[tuple[float, ...]] = []
    for _ in range(round(duration_s * cfg.control.rate_hz)):
        t_s = (loop.now_ns + period_ns - start_ns) / NS_PER_S
        a, b = tilt_rad(t_s)
        loop.tick(Setpoint(SetpointMode.ANGLE, loop.now_ns, "analyze", a, b))
        if core.state != ServiceState.ACTIVE:
            raise ClosedLoopError(f"the driver left ACTIVE at t = {t_s:.3f} s: {core.state.value}")
        c = core.ws.clamp(a, b)
        p = sim.plant
        rows.append(
            (t_s, a, b, c.alpha_rad, c.beta_rad, *core.kin.legs(c.alpha_rad, c.beta_rad), *p.legs_mm, *p.forces_n, *p.q, *p.qd)
        )
    data = np.array(rows)
    return ClosedLoopRun(
        data[:, 0], data[:, 1:3], data[:, 3:5], data[:, 5:8], data[:, 8:11], data[:, 11:14], data[:, 14:17], data[:, 17:20]
    )


def paper_alpha(t_s: float) -> tuple[float, float]:
    """The paper's Fig. 14/24 trajectory: α = (π/9)·sin t, β = 0 (rad)."""
    return math.pi / 9.0 * math.sin(t_s), 0.0


@dataclass(frozen=True)
class ClosedLoopSummary:
    """The figures of one run, from ``settled_s`` on (the start's transient left out)."""

    feedforward: bool
    settled_s: float
    length_error_rms_mm: float  # the legs against their lengths at the reachable tilt
    length_error_max_mm: float
    tilt_error_rms_deg: float  # the plant's α, β against the reachable tilt
    tilt_error_max_deg: float
    reach_overshoot_deg: float  # how far |α| passes the largest reachable |α| (0: not at all)
    force_vs_model_rms_n: float  # the actuators' forces against inverse dynamics at the plant's own q, q̇, q̈
    force_vs_model_max_n: float
    force_vs_nominal_rms_n: float  # ... along the asked trajectory, where it is reachable and 0.5 s from the edge

    def as_dict(self) -> dict[str, float | bool]:
        return dict(self.__dict__)


def summarize(
    run: ClosedLoopRun, inverse_dynamics: np.ndarray, nominal: np.ndarray, feedforward: bool, settled_s: float = 1.0
) -> ClosedLoopSummary:
    """``inverse_dynamics``: the model's forces at the run's own states; ``nominal``: along the asked trajectory."""
    k = run.t_s >= settled_s
    dl = (run.legs_mm - run.reference_mm)[k]
    dt = np.degrees(run.q[:, :2] - run.reachable_rad)[k]
    df = (run.forces_n - inverse_dynamics)[k]
    clamped = ~np.all(np.isclose(run.setpoint_rad, run.reachable_rad, atol=1e-9), axis=1)
    near = max(1, round(0.5 / float(run.t_s[1] - run.t_s[0])))
    near_edge = np.convolve(clamped.astype(float), np.ones(2 * near + 1), mode="same") > 0.0
    dn = (run.forces_n - nominal)[k & ~near_edge]
    edge = float(np.abs(run.reachable_rad[k, 0]).max())
    return ClosedLoopSummary(
        feedforward,
        settled_s,
        float(np.sqrt(np.mean(dl**2))),
        float(np.abs(dl).max()),
        float(np.sqrt(np.mean(dt**2))),
        float(np.abs(dt).max()),
        max(0.0, math.degrees(float(np.abs(run.q[k, 0]).max()) - edge)),
        float(np.sqrt(np.mean(df**2))),
        float(np.abs(df).max()),
        float(np.sqrt(np.mean(dn**2))) if len(dn) else math.nan,
    )


PAPER_FLOW_MS = 2.5  # Fig. 25's "all loads": the duct at the paper's CFD flow speed
PAPER_DURATION_S = 4.0 * math.pi  # two periods, as the inverse-dynamics figures


@dataclass(frozen=True)
class PaperRun:
    """One closed-loop run of Fig. 24/25 with the model's forces beside it."""

    run: ClosedLoopRun
    model_n: np.ndarray  # (n, 3) inverse dynamics at the plant's own q, q̇, q̈ (q̈ by differences)
    nominal_n: np.ndarray  # (n, 3) inverse dynamics along the asked α = (π/9)·sin t (today's Fig. 25)
    summary: ClosedLoopSummary


def paper_runs(cfg: Config, duration_s: float = PAPER_DURATION_S) -> tuple[PaperRun, PaperRun]:
    """Fig. 24/25 through the simulator: α = (π/9)·sin t, β = 0, all loads (the duct at 2.5 m/s), the plant
    as configured (``sim.mismatch``), without and with the load feedforward."""
    base = replace(cfg, environment=replace(cfg.environment, flow_speed_ms=PAPER_FLOW_MS))
    dyn = Dynamics(base)
    out = []
    for ff in (False, True):
        run = run_closed_loop(replace(base, control=replace(base.control, load_feedforward=ff)), paper_alpha, duration_s)
        qdd = np.gradient(run.qd, run.t_s, axis=0)
        model = np.array([dyn.actuator_forces(q, qd, a) for q, qd, a in zip(run.q, run.qd, qdd)])
        amp, h_m = math.pi / 9.0, float(run.q[0, 2])
        nominal = np.array(
            [
                dyn.actuator_forces(
                    np.array([amp * math.sin(t), 0.0, h_m]),
                    np.array([amp * math.cos(t), 0.0, 0.0]),
                    np.array([-amp * math.sin(t), 0.0, 0.0]),
                )
                for t in run.t_s
            ]
        )
        out.append(PaperRun(run, model, nominal, summarize(run, model, nominal, ff)))
    return out[0], out[1]
