"""As fast as possible: the simulator driven by a scripted target trajectory, no bus, no clock pacing."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.inputs import SimInputs
from firmware_sim.sim import Frame, Simulator
from tvc.config import Config
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.workspace import Workspace
from tvc.protocol.codec import GROUP_NODE, Action, Control, GroupTarget
from tvc.units import NS_PER_S


@dataclass(frozen=True)
class OfflineResult:
    sim_duration_s: float
    wall_s: float
    real_time_factor: float
    physics_rate_hz: float
    length_error_rms_mm: float
    length_error_max_mm: float
    legs_min_mm: float
    legs_max_mm: float

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


def paper_trajectory(t_s: float) -> tuple[float, float]:
    """α = (π/9)·sin t, β = (π/9)·cos t (rad)."""
    return math.pi / 9 * math.sin(t_s), math.pi / 9 * math.cos(t_s)


def run_offline(
    cfg: Config, duration_s: float, command_rate_hz: float = 200.0, settle_s: float = 0.5, inputs: SimInputs | None = None
) -> OfflineResult:
    """Enable the actuators, fly the paper's trajectory clamped to the reachable set, measure the tracking."""
    sim = Simulator(cfg)
    if inputs is not None:
        sim.apply_inputs(inputs)
    kin = Kinematics(cfg.geometry)
    ws = Workspace(kin, cfg.limits)
    codec = sim.codec
    period_ns = int(NS_PER_S / command_rate_hz)
    boot_ns = int(cfg.sim.boot_time_s * NS_PER_S) + sim.step_ns

    def send(msg: object) -> None:
        arbitration_id, data = codec.encode(msg)  # type: ignore[arg-type]
        sim.receive(Frame(arbitration_id, data))

    sim.advance(boot_ns)
    send(Control(GROUP_NODE, Action.ENABLE))
    start_ns = sim.now_ns
    errors: list[float] = []
    lo, hi = math.inf, -math.inf
    total_ns = int((duration_s + settle_s) * NS_PER_S)
    targets = []  # the trajectory is computed before the clock starts: the factor is the simulator's alone
    for k in range(total_ns // period_ns + 1):
        t_s = max(0.0, k * period_ns / NS_PER_S - settle_s)
        blend = min(1.0, t_s / 2.0)  # ease in from home over 2 s: no step at the start
        a, b = paper_trajectory(t_s)
        c = ws.clamp(a * blend, b * blend)
        targets.append((t_s, kin.legs(c.alpha_rad, c.beta_rad)))
    wall0 = time.perf_counter()
    k = 0
    while sim.now_ns - start_ns < total_ns:
        t_s, target = targets[k]
        send(GroupTarget(target, k))
        k += 1
        sim.advance(sim.now_ns + period_ns)
        legs = sim.plant.legs_mm
        lo, hi = min(lo, float(legs.min())), max(hi, float(legs.max()))
        if t_s > 0.0:
            errors.extend(np.abs(legs - np.array(target)))
    wall = time.perf_counter() - wall0
    sim_s = (sim.now_ns - start_ns) / NS_PER_S
    err = np.array(errors)
    return OfflineResult(
        sim_s, wall, sim_s / wall, cfg.sim.physics_rate_hz, float(np.sqrt(np.mean(err**2))), float(err.max()), lo, hi
    )
