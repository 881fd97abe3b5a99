"""A restart (hold → active) when the setpoint is close to the estimate, and a starved host's holds, in virtual time.

From the estimate, the limiter covers a gap of a few tenths of a degree with a doublet of its full acceleration,
which the load feedforward carries as offsets of several mm; a late tick holds them, and the legs go there. Within
``RESTART_SNAP_RAD`` the trajectory starts on the setpoint instead (docs/faults.md, "After a hold")."""

import itertools
import math
import random

from tests.support.rig import Rig
from tvc.config import load_config
from tvc.control.status import ServiceState
from tvc.control.tick import RESTART_SNAP_RAD
from tvc.protocol.codec import FaultMode


def held_then_restarted(setpoint_deg: tuple[float, float]):
    """Active at (5°, 5°); actuator 2 silent until the service holds, then the setpoint moves to ``setpoint_deg``
    for 0.1 s; heard again: the outputs from the first active tick on, 0.5 s."""
    rig = Rig()
    rig.active()
    rig.run(2.0, rig.angle(5.0, 5.0))
    rig.sim.inject(2, FaultMode.SILENT)
    outs = rig.run(0.5, rig.angle(5.0, 5.0), until=lambda o: o.status.state == ServiceState.HOLD)
    assert outs[-1].status.state == ServiceState.HOLD
    rig.run(0.1, rig.angle(*setpoint_deg))
    rig.sim.inject(2, FaultMode.NONE)
    outs = rig.run(1.0, rig.angle(*setpoint_deg), until=lambda o: o.status.state == ServiceState.ACTIVE)
    assert outs[-1].status.state == ServiceState.ACTIVE
    return [outs[-1], *rig.run(0.5, rig.angle(*setpoint_deg))]


def largest_offset_mm(outs) -> float:
    return max(abs(x) for o in outs for x in o.status.feedforward.offsets_mm)


def test_a_restart_close_to_the_setpoint_starts_on_it_without_the_feedforwards_doublet():
    snapped = held_then_restarted((5.2, 5.1))  # 0.22° from where the legs were held
    first = snapped[0].status
    assert math.hypot(first.limited.alpha_deg - 5.2, first.limited.beta_deg - 5.1) < 1e-9  # on the setpoint
    assert largest_offset_mm(snapped) < 0.3  # statics only: before the change, 3.6-4.8 mm in the first tick
    est = snapped[-1].status.estimate
    assert math.hypot(est.alpha_deg - 5.2, est.beta_deg - 5.1) < 0.02  # the PID took the gap
    step_mm = load_config().control.leg_speed_max_mm_s / 200.0  # one tick's leg step at 200 Hz
    targets = [o.group_target_mm for o in snapped]
    assert all(max(abs(a - b) for a, b in zip(t0, t1)) <= step_mm + 0.3 for t0, t1 in itertools.pairwise(targets))


def test_a_restart_farther_than_the_snap_flies_the_limiters_path_with_the_feedforward():
    far = held_then_restarted((6.0, 5.0))  # 1°: a real move, the model's forces carry it
    assert math.radians(1.0) > RESTART_SNAP_RAD
    first = far[0].status
    assert abs(first.limited.alpha_deg - 6.0) > 0.5  # it starts from the estimate
    assert largest_offset_mm(far) > 1.0
    est = far[-1].status.estimate
    assert math.hypot(est.alpha_deg - 6.0, est.beta_deg - 5.0) < 0.05


def test_a_starved_host_holding_still_does_not_move_the_thruster():
    """10 % of the ticks 2-30 periods late and 30 % of the simulator's frame batches up to 150 ms late, 10 s held
    at (5°, 5°): the actuators go silent and come back (holds, restarts); the legs stay within 0.1 mm of where they
    were (before the snap: 3.97 mm, a limit cycle of the PID saturated at 5° after the restarts' doublets)."""
    rig = Rig()
    rig.active()
    rig.run(3.0, rig.angle(5.0, 5.0))
    held_mm = rig.outputs[-1].status.legs_measured_mm
    rng = random.Random(2)
    pending: list = []
    advance = rig.loop.sim.advance

    def late_frames(now_ns):
        delay_ns = rng.uniform(0, 150e6) if rng.random() < 0.3 else 0.0
        pending.extend((now_ns + delay_ns, f) for f in advance(now_ns))
        due = [f for t, f in pending if t <= now_ns]
        pending[:] = [(t, f) for t, f in pending if t > now_ns]
        return due

    rig.loop.sim.advance = late_frames
    states, moved_mm = set(), 0.0
    end = rig.now_ns + 10 * 10**9
    while rig.now_ns < end:
        out = rig.tick(rig.angle(5.0, 5.0), periods=rng.randint(2, 30) if rng.random() < 0.1 else 1)
        states.add(out.status.state)
        if out.status.legs_measured_mm is not None:
            moved_mm = max(moved_mm, *(abs(a - b) for a, b in zip(out.status.legs_measured_mm, held_mm)))
    assert ServiceState.HOLD in states  # the starvation did make the actuators silent
    assert moved_mm < 0.1, moved_mm
