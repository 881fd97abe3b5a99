"""Step-response, reach-edge and circle-tracking figures of the driver against the simulator, in virtual time."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tests.support.rig import Rig
from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle

SETTLE_AFTER_S = 0.25
# the demo script's steps held ≥ 0.8 s, by their final value: from the circle's end (0°, 20°) to β +10°, to α -12°,
# to (8°, -8°), and after the link loss (the driver at neutral) to (6°, 6°)
DEMO_STEPS_DEG = [(0.0, 10.0), (-12.0, 0.0), (8.0, -8.0), (6.0, 6.0)]
FINAL_NEUTRAL_DEG = (0.0, 0.0)  # and back to neutral at the end


@dataclass(frozen=True)
class StepFigures:
    overshoot_deg: float  # the estimate beyond the final limited setpoint, along the step
    settle_error_deg: float  # the largest error from SETTLE_AFTER_S after the limited setpoint arrived
    settling_time_s: float  # after the limited setpoint arrived, until the error stays within 0.2°


def step_response(rig: Rig, alpha_deg: float, beta_deg: float, rest_s: float = 0.4, after_s: float = 0.7) -> StepFigures:
    """From rest at neutral, a step to (α, β); overshoot and settling measured on the FK estimate."""
    rig.run(rest_s, rig.angle(0.0, 0.0))
    outs = rig.run(after_s + 0.6, rig.angle(alpha_deg, beta_deg))
    lim = np.array([[o.status.limited.alpha_deg, o.status.limited.beta_deg] for o in outs])
    est = np.array([[o.status.estimate.alpha_deg, o.status.estimate.beta_deg] for o in outs])
    final = lim[-1]
    arrive = next(k for k in range(len(lim)) if np.hypot(*(lim[k] - final)) < 1e-9)
    err = np.hypot(*(est - final).T)
    k_settle = arrive + round(SETTLE_AFTER_S * rig.cfg.control.rate_hz)
    assert k_settle < len(err) - 10, "the run ended before the step settled"
    bad = np.nonzero(err[arrive:] > 0.2)[0]
    return StepFigures(
        float(np.max((est - final) @ (final / np.linalg.norm(final)))),
        float(err[k_settle:].max()),
        float((bad[-1] + 1) / rig.cfg.control.rate_hz) if bad.size else 0.0,
    )


def edge_excess_deg(rig: Rig, phi_deg: float, rate_deg_s: float = 30.0, seconds: float = 1.6) -> float:
    """A rate stream (ArduSub's 30°/s) into the reach's edge along φ: how far the estimate passes the boundary
    the limiter stops at (the reachable set with the stroke margin), radially, in degrees (negative: it stays inside)."""
    rig.run(0.3, rig.angle(0.0, 0.0))
    c, s = math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg))
    rate = math.radians(rate_deg_s)
    outs = rig.run(seconds, Setpoint(SetpointMode.RATE, 0, "test", 0.0, 0.0, rate * c, rate * s))
    ws = rig.core.ws
    worst = -math.inf
    for o in outs:
        e = o.status.estimate
        a, b = math.radians(e.alpha_deg), math.radians(e.beta_deg)
        worst = max(worst, math.degrees(math.hypot(a, b) - ws.max_tilt_exact(math.atan2(b, a), 1e-7)))
    return worst


def circle_tracking(
    rig: Rig, seconds: float = 9.0, skip_s: float = 5.0, scale: float = 0.7, stream_hz: float | None = None
) -> tuple[float, float]:
    """The paper's circle scaled to 14°, 1 rad/s: (RMS, max) of the estimate against the limited setpoint after
    ``skip_s``; ``stream_hz``: the setpoint changes at this rate only (an autopilot's stream), else every tick."""

    def sp(t: float) -> Setpoint:
        a, b = paper_circle(t if stream_hz is None else math.floor(t * stream_hz) / stream_hz)
        return Setpoint(SetpointMode.ANGLE, 0, "test", a * scale, b * scale)

    outs = rig.run(seconds, sp)
    errs = []
    for o in outs[round(skip_s * rig.cfg.control.rate_hz) :]:
        s = o.status
        errs.append(math.hypot(s.estimate.alpha_deg - s.limited.alpha_deg, s.estimate.beta_deg - s.limited.beta_deg))
    e = np.array(errs)
    return float(np.sqrt(np.mean(e**2))), float(e.max())


def duct_rig(**overrides) -> Rig:
    """The paper circle's conditions: duct loads at 2.5 m/s, the actuators' buoyancy from their displacement."""
    overrides.setdefault("environment", {})["flow_speed_ms"] = 2.5
    overrides.setdefault("actuator", {})["buoyancy_mode"] = "displacement"
    return Rig(**overrides)


def mismatch(sign: float) -> dict:
    """Issue 16.2's wrong model, as ``[sim]`` overrides: masses and inertias ±20 %, buoyancy ±10 %, duct
    coefficients ±30 %, a force-sensor bias and 2 N RMS noise."""
    return {
        "mismatch": {
            "mass_scale": 1 + 0.2 * sign,
            "inertia_scale": 1 + 0.2 * sign,
            "buoyancy_scale": 1 + 0.1 * sign,
            "duct_lift_scale": 1 + 0.3 * sign,
            "duct_drag_scale": 1 + 0.3 * sign,
            "duct_moment_scale": 1 + 0.3 * sign,
            "force_bias_n": [6.0 * sign, -4.0, 3.0],
            "force_noise_n": 2.0,
        }
    }
