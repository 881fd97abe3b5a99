"""Hostile CAN frames against the driver's pure core and the simulator in virtual time (issue 15.8).

The fuzz found that a forged feedback with a length of 0 mm raised InputError out of the tick (forward
kinematics refuses lengths ≤ 0 with InputError, and the tick caught only ForwardKinematicsError): on the bus
that killed the loop. Now it is an fk_failure, with the out_of_stroke fault the table names.
"""

from firmware_sim.sim import Frame
from tests.support.can_fuzz import WILD_LENGTHS_MM, CanFuzzer
from tests.support.rig import Rig
from tvc.control.tick import ServiceState


def _forged_ticks(rig, fuzz, frames_per_tick, ticks):
    """Tick with the forger's frames heard after the actuators' own in each tick (the newest wins)."""
    advance = rig.sim.advance

    def with_forged(until_ns):
        real = advance(until_ns)
        return real + [Frame(aid, data, ext, timestamp_ns=until_ns) for aid, data, ext in frames_per_tick(real)]

    rig.sim.advance = with_forged
    try:
        return [rig.tick(rig.angle(6.0, 3.0)) for _ in range(ticks)]
    finally:
        rig.sim.advance = advance


def _inside(rig, outs):
    lim = rig.cfg.limits
    return all(lim.stroke_min_mm <= x <= lim.stroke_max_mm for o in outs if o.group_target_mm for x in o.group_target_mm)


def test_forged_feedback_with_wild_lengths_is_a_fault_never_a_raise_or_a_target_outside_the_stroke():
    rig = Rig().active()
    rig.run(0.5, rig.angle(6.0, 3.0))
    fuzz = CanFuzzer(15, rig.sim.codec, rig.cfg.can.node_ids)
    for length in WILD_LENGTHS_MM:  # the forger's frame is the newest at every tick
        outs = _forged_ticks(rig, fuzz, lambda _, length=length: [fuzz.forged_feedback(2, length)], 20)
        kinds = {f.kind.value for o in outs for f in o.status.faults}
        assert "out_of_stroke" in kinds or "sensor_jump" in kinds, (length, kinds)
        assert _inside(rig, outs)
    assert rig.core.counters.fk_failures > 0  # 0 mm and the 20-bit maximum have no pose
    assert rig.core.state == ServiceState.DISABLED  # out_of_stroke = "disable"
    outs = rig.run(4.0, rig.angle(6.0, 3.0), until=lambda o: o.status.state == ServiceState.ACTIVE)
    assert outs[-1].status.state == ServiceState.ACTIVE and _inside(rig, outs)  # the real readings back: re-enabled


def test_a_seeded_stream_of_every_hostile_kind_never_raises_and_never_leaves_the_stroke():
    rig = Rig().active()
    fuzz = CanFuzzer(1508, rig.sim.codec, rig.cfg.can.node_ids)

    def frames(real):
        out = [fuzz.junk() for _ in range(20)] + [fuzz.foreign_heartbeat(), fuzz.forged_param_answer(1)]
        for f in real:  # this tick's real feedback, replayed as it was and with a stale counter
            if f.arbitration_id == 0x24:
                out += [(f.arbitration_id, f.data, False), fuzz.stale((f.arbitration_id, f.data, False))]
        for aid, data, ext in out:  # the simulator hears them too
            rig.sim.receive(Frame(aid, data, ext))
        return out

    outs = _forged_ticks(rig, fuzz, frames, 400)
    assert _inside(rig, outs)
    rejected = rig.bus.rejected
    assert rejected["bad_length"] > 500 and rejected["unknown_id"] > 1000 and rejected["foreign"] > 2000
    assert outs[-1].status.state == ServiceState.ACTIVE, outs[-1].status.faults  # none of it is a fault
    # the simulator's firmwares counted what was addressed to them and did not fit (8-bit rolling counters)
    assert all(fw.rejected > 0 for fw in rig.sim.nodes)
