"""Setpoints: what the thruster is asked to do, where it came from and when; their validation; the scripted
trajectories of the demo and the tests.

Every source (MAVLink, the local scripted source) hands its setpoints to ``tvc.io.mailbox.SetpointMailbox``,
which validates them here; the control tick reads only the newest one.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from tvc.errors import InputError
from tvc.frozen import quick_init

MAX_ANGLE_RAD = math.radians(90.0)
MAX_RATE_RADS = math.radians(360.0)


class SetpointMode(enum.Enum):
    ANGLE = "angle"  # go to (alpha, beta)
    RATE = "rate"  # move at (alpha_rate, beta_rate)
    NEUTRAL = "neutral"  # go to α = β = 0


@quick_init
@dataclass(frozen=True)
class Setpoint:
    mode: SetpointMode
    stamp_ns: int  # monotonic time of arrival
    origin: str  # "mavlink", "local", ...
    alpha_rad: float = 0.0
    beta_rad: float = 0.0
    alpha_rate_rads: float = 0.0
    beta_rate_rads: float = 0.0


def validate(sp: Setpoint) -> Setpoint:
    """Raise InputError for non-finite or absurd values; the workspace clamp handles merely large ones."""
    values = (sp.alpha_rad, sp.beta_rad, sp.alpha_rate_rads, sp.beta_rate_rads)
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        raise InputError(f"setpoint from {sp.origin} has non-finite values {values!r}")
    if sp.mode == SetpointMode.ANGLE and max(abs(sp.alpha_rad), abs(sp.beta_rad)) > MAX_ANGLE_RAD:
        raise InputError(
            f"setpoint from {sp.origin}: angle beyond ±90° ({math.degrees(sp.alpha_rad):.1f}°, {math.degrees(sp.beta_rad):.1f}°)"
        )
    if sp.mode == SetpointMode.RATE and max(abs(sp.alpha_rate_rads), abs(sp.beta_rate_rads)) > MAX_RATE_RADS:
        raise InputError(f"setpoint from {sp.origin}: rate beyond ±360°/s")
    return sp


@dataclass(frozen=True)
class ScriptStep:
    until_s: float
    kind: str  # "hold", "circle", "silence"
    alpha_deg: float = 0.0
    beta_deg: float = 0.0
    name: str = ""


PAPER_AMPLITUDE_RAD = math.pi / 9


def paper_circle(t_s: float) -> tuple[float, float]:
    """α_s = (π/9)·sin t, β_s = (π/9)·cos t."""
    return PAPER_AMPLITUDE_RAD * math.sin(t_s), PAPER_AMPLITUDE_RAD * math.cos(t_s)


class ScriptedSource:
    """A trajectory as a pure function of time since start: the demo's and the tests' autopilot stand-in."""

    def __init__(self, steps: list[ScriptStep], origin: str = "local") -> None:
        self.steps = steps
        self.origin = origin
        self.duration_s = steps[-1].until_s if steps else 0.0

    def step_at(self, t_s: float) -> ScriptStep | None:
        """The step that plays at t_s (None after the end)."""
        return next((step for step in self.steps if t_s < step.until_s), None)

    def at(self, t_s: float, now_ns: int) -> Setpoint | None:
        """The setpoint to send at t_s, or None during a 'silence' step (link loss)."""
        begin = 0.0
        for step in self.steps:
            if t_s < step.until_s:
                if step.kind == "silence":
                    return None
                if step.kind == "circle":
                    a, b = paper_circle(t_s - begin)
                    return Setpoint(SetpointMode.ANGLE, now_ns, self.origin, a, b)
                return Setpoint(
                    SetpointMode.ANGLE, now_ns, self.origin, math.radians(step.alpha_deg), math.radians(step.beta_deg)
                )
            begin = step.until_s
        return None
