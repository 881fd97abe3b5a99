"""firmware_sim in virtual time: state machine, watchdog, physics, faults, rejections."""

import math

import numpy as np
import pytest

from firmware_sim.offline import run_offline
from firmware_sim.sim import Frame, Simulator
from tvc.config import load_config
from tvc.mechanism.dynamics import Dynamics
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import (
    GROUP_NODE,
    Action,
    Codec,
    Control,
    ErrorFlag,
    FaultMode,
    Feedback,
    FirmwareState,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamId,
    ParamRead,
    ParamStatus,
    ParamWrite,
    SimFault,
    Target,
)

pytestmark = pytest.mark.parallel  # offline or virtual time: ./test runs it beside others

MS = 1_000_000


class Bench:
    """The simulator with a test client on its 'bus', in virtual time."""

    def __init__(self, **overrides):
        self.cfg = load_config(overrides=overrides or None)
        self.sim = Simulator(self.cfg)
        self.codec = Codec.from_file()
        self.kin = Kinematics(self.cfg.geometry)
        self.frames = []
        self.counter = 0

    def send(self, msg):
        self.sim.receive(Frame(*self.codec.encode(msg)))

    def raw(self, arbitration_id, data, extended=False):
        self.sim.receive(Frame(arbitration_id, data, is_extended_id=extended))

    def run(self, ms, targets=None, every_ms=5):
        start = self.sim.now_ns
        while self.sim.now_ns < start + ms * MS:
            if targets is not None and (self.sim.now_ns // MS) % every_ms == 0:
                self.send(GroupTarget(tuple(targets), self.counter))
                self.counter += 1
            self.frames.extend(self.sim.step())
        return self

    def decoded(self, kind, node=None):
        out = []
        for f in self.frames:
            try:
                m = self.codec.decode(f.arbitration_id, f.data)
            except Exception:
                continue
            if isinstance(m, kind) and (node is None or m.node == node):
                out.append(m)
        return out

    def last_heartbeat(self, node):
        return self.decoded(Heartbeat, node)[-1]

    def enabled(self):
        self.run(300)
        self.send(Control(GROUP_NODE, Action.ENABLE))
        return self.run(20)


def test_boot_then_idle_heartbeats_at_10hz():
    b = Bench().run(1000)
    for node in (1, 2, 3):
        hbs = b.decoded(Heartbeat, node)
        assert hbs[0].state == FirmwareState.BOOT
        assert hbs[-1].state == FirmwareState.IDLE
        assert 9 <= len(hbs) <= 11
        assert hbs[-1].protocol_version == 1
        assert hbs[-1].uptime_ms == pytest.approx(1000, abs=100)


def test_booting_a_node_hears_only_the_estop_and_keeps_it_after_boot():
    b = Bench().run(50)
    assert b.sim.nodes[0].state == FirmwareState.BOOT
    b.send(Control(GROUP_NODE, Action.ENABLE))  # ignored while booting
    b.send(Control(1, Action.ESTOP))
    b.run(50)
    assert b.sim.nodes[0].state == FirmwareState.ESTOP and b.sim.nodes[1].state == FirmwareState.BOOT
    b.run(500)
    assert [b.last_heartbeat(n).state for n in (1, 2, 3)] == [FirmwareState.ESTOP, FirmwareState.IDLE, FirmwareState.IDLE]


def test_at_rest_under_load_the_forces_match_the_quasi_static_model():
    b = Bench().enabled().run(3000, targets=Kinematics(load_config().geometry).legs(0.0, 0.0))
    expected = Dynamics(b.cfg).statics(np.array([0.0, 0.0, 0.33]))
    fbs = [b.decoded(Feedback, n)[-1] for n in (1, 2, 3)]
    assert [f.force_n for f in fbs] == pytest.approx(list(expected), abs=1.0)
    assert [f.state for f in fbs] == [FirmwareState.ENABLED] * 3


def test_forces_at_a_tilt_match_statics():
    b = Bench().enabled()
    target = b.kin.legs(math.radians(10), math.radians(-5))
    b.run(8000, targets=target)
    q = np.array(
        [*(lambda s: (s.pose.alpha_rad, s.pose.beta_rad, s.pose.p_mm[2] * 1e-3))(b.kin.forward(tuple(b.sim.plant.legs_mm)))]
    )
    expected = Dynamics(b.cfg).statics(q)
    assert b.sim.plant.forces_n == pytest.approx(expected, abs=1.5)


def test_a_step_settles_with_the_paper_gains_inside_the_stroke():
    b = Bench().enabled()
    target = np.array(b.kin.legs(math.radians(10), 0.0))
    lo, hi = np.inf, -np.inf
    errors = []
    for _ in range(60):
        b.run(100, targets=target)
        legs = b.sim.plant.legs_mm
        lo, hi = min(lo, legs.min()), max(hi, legs.max())
        errors.append(np.abs(legs - target).max())
    assert lo >= b.cfg.limits.stroke_min_mm and hi <= b.cfg.limits.stroke_max_mm
    assert errors[9] < 1.5  # 1 s after a 10 mm step
    assert errors[-1] < 0.05  # 6 s: the integral has taken the load
    assert max(errors[10:]) <= errors[9] + 1e-6  # no overshoot growing afterwards


def test_feedback_echoes_the_counter_and_follows_every_target():
    b = Bench().enabled()
    b.frames.clear()
    b.run(100, targets=b.kin.legs(0.0, 0.0), every_ms=5)
    fbs = b.decoded(Feedback, 2)
    assert len(fbs) >= 19  # one per target (20 sent)
    assert fbs[-1].counter == (b.counter - 1) & 0xF


def test_watchdog_holds_when_targets_stop_and_resumes():
    b = Bench().enabled()
    b.run(500, targets=b.kin.legs(0.0, 0.0))
    b.run(150)
    assert b.sim.nodes[0].state == FirmwareState.ENABLED
    b.run(100)  # > 200 ms without a target
    assert all(fw.state == FirmwareState.HOLDING for fw in b.sim.nodes)
    hb = b.run(120).last_heartbeat(1)
    assert hb.state == FirmwareState.HOLDING and ErrorFlag.WATCHDOG in hb.error_flags
    legs_before = b.sim.plant.legs_mm.copy()
    b.run(1000)
    assert b.sim.plant.legs_mm == pytest.approx(legs_before, abs=0.05)  # held under load
    b.run(20, targets=b.kin.legs(0.0, 0.0))
    assert b.sim.nodes[0].state == FirmwareState.ENABLED


def test_watchdog_timeout_is_settable():
    b = Bench().enabled()
    b.send(Control(1, Action.SET_WATCHDOG, 50))
    b.run(40, targets=b.kin.legs(0, 0)).run(70)
    assert b.sim.nodes[0].state == FirmwareState.HOLDING
    assert b.sim.nodes[1].state == FirmwareState.ENABLED


def test_brake_watchdog_action_locks_the_leg():
    b = Bench(sim={"watchdog_action": "brake"}).enabled().run(300, targets=Kinematics(load_config().geometry).legs(0, 0))
    b.run(400)
    assert b.sim.nodes[0].state == FirmwareState.HOLDING
    assert b.sim.plant.leg_velocities_mms == pytest.approx([0, 0, 0], abs=1e-9)


def test_estop_from_any_state_and_clear():
    b = Bench().enabled()
    b.send(Control(GROUP_NODE, Action.ESTOP))
    b.run(10, targets=b.kin.legs(0.1, 0.0))
    assert all(fw.state == FirmwareState.ESTOP for fw in b.sim.nodes)
    legs = b.sim.plant.legs_mm.copy()
    b.run(500, targets=b.kin.legs(0.1, 0.0))
    assert b.sim.plant.legs_mm == pytest.approx(legs, abs=1e-9)  # brake: no motion
    b.send(Control(GROUP_NODE, Action.CLEAR_FAULT))
    b.run(10)
    assert all(fw.state == FirmwareState.IDLE for fw in b.sim.nodes)


@pytest.mark.parametrize(
    "what,flag",
    [
        ("unknown_command", ErrorFlag.UNKNOWN_COMMAND),
        ("wrong_length", ErrorFlag.BAD_FRAME),
        ("out_of_stroke", ErrorFlag.TARGET_OUT_OF_STROKE),
        ("not_enabled", ErrorFlag.NOT_ENABLED),
    ],
)
def test_bad_frames_are_rejected_flagged_counted_and_do_not_move(what, flag):
    b = Bench()
    if what == "not_enabled":
        b.run(300)
    else:
        b.enabled().run(500, targets=b.kin.legs(0, 0))
    legs = b.sim.plant.legs_mm.copy()
    target_before = b.sim.nodes[0].target_mm
    for _ in range(5):
        if what == "unknown_command":
            b.raw(0x028, b"\x00" * 8)
        elif what == "wrong_length":
            b.raw(0x023, b"\x00\x00")
        elif what == "out_of_stroke":
            b.send(Target(1, 360.0, 1))
        else:
            b.send(Target(1, 330.0, 1))
        b.run(2)
    b.run(110, targets=None if what == "not_enabled" else b.kin.legs(0, 0))
    hb = b.last_heartbeat(1)
    assert flag in hb.error_flags
    assert hb.rejected_frames >= 5
    assert b.sim.nodes[0].target_mm == target_before or math.isnan(target_before)
    assert b.sim.plant.legs_mm == pytest.approx(legs, abs=0.05)
    assert b.last_heartbeat(2).rejected_frames == 0


def test_foreign_and_extended_frames_are_ignored():
    b = Bench().run(300)
    b.raw(0x7E4, b"\x00" * 8)
    b.raw(0x024, b"\x00" * 8, extended=True)
    b.run(150)
    assert b.sim.foreign_frames == 2
    assert all(b.last_heartbeat(n).rejected_frames == 0 for n in (1, 2, 3))


def test_parameters_read_write_and_refuse():
    b = Bench().run(300)
    b.send(ParamRead(1, ParamId.KP))
    b.send(ParamWrite(2, ParamId.KD, 12000.0))
    b.send(ParamWrite(3, ParamId.FEEDBACK_RATE_HZ, 1e6))
    b.send(ParamWrite(3, ParamId.PROTOCOL_VERSION, 2.0))
    b.send(ParamRead(1, 99))
    b.run(5)
    answers = {(a.node, a.param): a for a in b.decoded(ParamAnswer)}
    assert answers[(1, ParamId.KP)] == ParamAnswer(1, ParamId.KP, ParamStatus.OK, 60000.0)
    assert answers[(2, ParamId.KD)].status == ParamStatus.OK and b.sim.nodes[1].params[ParamId.KD] == 12000.0
    assert answers[(3, ParamId.FEEDBACK_RATE_HZ)].status == ParamStatus.OUT_OF_RANGE
    assert answers[(3, ParamId.FEEDBACK_RATE_HZ)].value == 100.0  # the value still in force
    assert answers[(3, ParamId.PROTOCOL_VERSION)].status == ParamStatus.READ_ONLY
    assert answers[(1, 99)].status == ParamStatus.UNKNOWN_PARAM


def test_home_sets_the_sensor_reference():
    b = Bench().run(300)
    b.send(ParamWrite(1, ParamId.HOME_LENGTH_MM, 322.0))
    b.send(Control(1, Action.HOME))
    b.run(120)
    assert b.decoded(Feedback, 1)[-1].length_mm == pytest.approx(322.0, abs=0.01)
    assert b.decoded(Feedback, 2)[-1].length_mm == pytest.approx(322.49, abs=0.01)


# ---------------------------------------------------------------- faults


def fault_bench():
    b = Bench().enabled()
    b.run(1000, targets=b.kin.legs(0, 0))
    b.frames.clear()
    return b


def test_silent_node_sends_nothing_and_trips_its_own_watchdog():
    b = fault_bench()
    b.send(SimFault(2, FaultMode.SILENT))
    b.run(500, targets=b.kin.legs(0, 0))
    assert len(b.decoded(Heartbeat, 2)) <= 1 and len(b.decoded(Feedback, 2)) <= 1
    assert len(b.decoded(Feedback, 1)) >= 90
    assert b.sim.nodes[1].state == FirmwareState.HOLDING
    b.send(SimFault(2, FaultMode.NONE))  # the injection channel is heard even by a silent node
    b.frames.clear()
    b.run(200, targets=b.kin.legs(0, 0))
    assert len(b.decoded(Feedback, 2)) >= 30


def test_stuck_sensor_freezes_the_reading_while_the_leg_moves():
    b = fault_bench()
    b.send(SimFault(1, FaultMode.SENSOR_STUCK))
    b.run(1500, targets=b.kin.legs(0.15, 0.0))
    readings = {round(f.length_mm, 4) for f in b.decoded(Feedback, 1)[5:]}
    assert len(readings) == 1
    assert abs(b.decoded(Feedback, 2)[-1].length_mm - 322.49) > 2.0  # the others moved


def test_drifting_sensor_drives_the_real_leg_away():
    b = fault_bench()
    b.send(SimFault(1, FaultMode.SENSOR_DRIFT, 1.0))  # +1 mm/s on the reading
    b.run(3000, targets=b.kin.legs(0, 0))
    reading = b.decoded(Feedback, 1)[-1].length_mm
    true = b.sim.plant.legs_mm[0]
    assert reading - true == pytest.approx(3.0, abs=0.1)
    assert true < 322.49 - 2.0


def test_large_sensor_spike_faults_the_firmware():
    b = fault_bench()
    b.send(SimFault(3, FaultMode.SENSOR_SPIKE, 8.0))
    b.run(200, targets=b.kin.legs(0, 0))
    hb = b.run(120).last_heartbeat(3)
    assert hb.state == FirmwareState.FAULT and ErrorFlag.SENSOR_FAULT in hb.error_flags


def test_jam_reaches_the_force_limit_without_motion_and_faults():
    b = fault_bench()
    b.send(SimFault(1, FaultMode.JAM))
    b.run(10, targets=b.kin.legs(0, 0))
    before = b.sim.plant.legs_mm[0]
    b.run(5000, targets=b.kin.legs(0.15, 0.0))  # the integral winds the force up to the limit in about 3 s
    assert b.sim.plant.legs_mm[0] == pytest.approx(before, abs=1e-6)
    hb = b.run(120).last_heartbeat(1)
    assert hb.state == FirmwareState.FAULT
    assert ErrorFlag.JAM in hb.error_flags and ErrorFlag.FORCE_LIMIT in hb.error_flags


def test_stall_lets_the_load_push_the_leg_back():
    b = fault_bench()
    b.send(SimFault(2, FaultMode.STALL, 40.0))  # below the ~98 N it must hold
    b.run(1000, targets=b.kin.legs(0, 0))
    assert b.sim.plant.legs_mm[1] < 322.49 - 2.0
    assert ErrorFlag.FORCE_LIMIT in b.sim.nodes[1].errors


def test_corrupt_frames_are_malformed_on_the_wire():
    b = fault_bench()
    b.send(SimFault(1, FaultMode.CORRUPT_FRAMES, 1.0))
    b.run(300, targets=b.kin.legs(0, 0))
    node1 = [f for f in b.frames if f.arbitration_id >> 5 == 1]
    bad_len = [f for f in node1 if len(f.data) != b.codec.db.get_message_by_frame_id(f.arbitration_id).length]
    fb = b.decoded(Feedback, 1)
    sent = (b.counter - 1) & 0xF
    bad_counter = [f for f in fb if f.counter not in {(sent - k) & 0xF for k in range(3)}]
    assert len(node1) > 30 and len(bad_len) > 5 and len(bad_counter) > 5
    assert all(len(f.data) == 8 for f in b.frames if f.arbitration_id == 0x044)


def test_delayed_feedback_arrives_late():
    b = fault_bench()
    b.send(SimFault(2, FaultMode.DELAY_FEEDBACK, 50.0))
    b.run(3)
    b.frames.clear()
    b.run(40, targets=b.kin.legs(0, 0))
    assert not b.decoded(Feedback, 2) and b.decoded(Feedback, 1)
    b.run(40, targets=b.kin.legs(0, 0))
    assert b.decoded(Feedback, 2)


def test_reboot_goes_through_boot_and_comes_back_idle_flagged():
    b = fault_bench()
    b.send(SimFault(3, FaultMode.REBOOT))
    b.run(50, targets=b.kin.legs(0, 0))
    assert b.sim.nodes[2].state == FirmwareState.BOOT
    hb = b.run(400).last_heartbeat(3)
    assert hb.state == FirmwareState.IDLE and ErrorFlag.REBOOTED in hb.error_flags
    assert hb.uptime_ms < 500


def test_offline_run_tracks_the_paper_trajectory_within_the_stroke():
    cfg = load_config()
    r = run_offline(cfg, duration_s=6.0)
    # open loop, the paper's actuator gains lag the 1 rad/s circle by a few mm and overshoot at its reversals;
    # the mechanical end stops (end_stop_margin_mm beyond the stroke) are the last word
    margin = cfg.sim.end_stop_margin_mm
    assert cfg.limits.stroke_min_mm - margin - 1e-6 <= r.legs_min_mm and r.legs_max_mm <= cfg.limits.stroke_max_mm + margin + 1e-6
    assert r.length_error_rms_mm < 4.0
    assert r.real_time_factor > 1.0


def test_the_length_sensor_model_quantizes_adds_bias_and_noise_and_lags():
    from firmware_sim.firmware import Faults, _Sensor

    ms = 1_000_000

    def true_mm(t_ns):
        return 300.0 + 10.0 * t_ns / 1e9  # a leg moving at 10 mm/s

    def run(noise_mm):
        s = _Sensor(0.01, noise_mm, 0.3, 1 * ms, 5 * ms, np.random.default_rng(3))
        out = []
        for k in range(2000):
            now = k * ms
            s.sample(now, true_mm(now), Faults(), 1e-3)
            out.append((now, s.reading()))
        return out[100:]

    exact = run(0.0)
    assert all(abs(r / 0.01 - round(r / 0.01)) < 1e-6 for _, r in exact)  # 0.01 mm steps
    assert all(r == pytest.approx(round((true_mm(t - 5 * ms) + 0.3) / 0.01) * 0.01, abs=1e-9) for t, r in exact)  # 5 ms late
    noisy = np.array([r - (true_mm(t - 5 * ms) + 0.3) for t, r in run(0.05)])
    assert abs(noisy.mean()) < 0.005 and noisy.std() == pytest.approx(np.sqrt(0.05**2 + 0.01**2 / 12), rel=0.1)


def test_the_model_refreshed_at_50_hz_tracks_like_one_refreshed_every_step():
    runs = {}
    for refresh_hz in (50.0, 1000.0):
        cfg = load_config(overrides={"sim": {"model_refresh_hz": refresh_hz}, "environment": {"flow_speed_ms": 2.5}})
        runs[refresh_hz] = run_offline(cfg, 4.0)
    assert runs[50.0].length_error_rms_mm == pytest.approx(runs[1000.0].length_error_rms_mm, rel=0.02)
    assert runs[50.0].legs_max_mm == pytest.approx(runs[1000.0].legs_max_mm, abs=0.05)


def test_every_transition_of_the_protocol_state_table():
    """The state machine of docs/protocol.md, row by row, on one node in virtual time."""
    from tvc.protocol.document import render

    table = [
        ln.split("|")[1].strip()
        for ln in render().split("## State machine")[1].split("##")[0].splitlines()
        if ln.startswith("| ") and not ln.startswith("| state")
    ]
    assert table == [s.name for s in FirmwareState]  # the document lists exactly the firmware's states
    b = Bench()
    fw = b.sim.nodes[0]
    home = b.kin.legs(0, 0)

    def state_after(ms, msg=None, targets=None):
        if msg is not None:
            b.send(msg)
        b.run(ms, targets=targets)
        return fw.state

    assert fw.state == FirmwareState.BOOT
    assert state_after(300) == FirmwareState.IDLE  # after the boot time
    assert state_after(20, Control(1, Action.ENABLE)) == FirmwareState.ENABLED
    assert state_after(300) == FirmwareState.HOLDING  # no target for the watchdog timeout
    assert state_after(20, targets=home) == FirmwareState.ENABLED  # the next accepted target
    assert state_after(20, Control(1, Action.DISABLE)) == FirmwareState.IDLE
    b.send(Control(1, Action.ENABLE))
    assert state_after(250) == FirmwareState.HOLDING
    assert state_after(20, Control(1, Action.DISABLE)) == FirmwareState.IDLE  # DISABLE from HOLDING too
    b.send(Control(1, Action.ENABLE))
    b.send(SimFault(1, FaultMode.JAM))
    assert state_after(3000, targets=b.kin.legs(0.28, 0.0)) == FirmwareState.FAULT  # leg 1 asked 16 mm shorter: JAM
    assert ErrorFlag.JAM in fw.errors
    b.send(SimFault(1, FaultMode.NONE))
    assert state_after(20, Control(1, Action.CLEAR_FAULT)) == FirmwareState.IDLE
    for reach in ((), (Control(1, Action.ENABLE),), (Control(1, Action.ENABLE), "wait")):  # ESTOP from IDLE, ENABLED, HOLDING
        for step in reach:
            if step == "wait":
                b.run(300)  # the watchdog trips: HOLDING
            else:
                b.send(step)
        b.run(20)
        assert state_after(20, Control(GROUP_NODE, Action.ESTOP)) == FirmwareState.ESTOP
        assert state_after(20, Control(1, Action.ENABLE)) == FirmwareState.ESTOP  # latched
        assert state_after(20, Control(1, Action.CLEAR_FAULT)) == FirmwareState.IDLE
    assert state_after(20, Control(1, Action.REBOOT)) == FirmwareState.BOOT
    assert state_after(300) == FirmwareState.IDLE and ErrorFlag.REBOOTED in fw.errors


def test_the_acceptance_filters_pass_every_frame_the_driver_sends_and_no_other_nodes():
    """The kernel filters ``tvc sim`` sets on socketcan (``Simulator.acceptance_filters``): every DBC message the
    driver sends to these nodes or the group passes one, the actuators' own and other nodes' ids pass none."""
    sim = Bench().sim
    filters = sim.acceptance_filters()
    assert filters is not None

    def accepted(arbitration_id):
        return any(arbitration_id & mask == can_id & mask for can_id, mask in filters)

    driver_sends = [m.frame_id for m in Codec.from_file().db.messages if "Driver" in m.senders]
    assert len(driver_sends) == 3 + 5 * 3  # group control, target, SimLoad; per node control, target, params, SimFault
    assert all(accepted(i) for i in driver_sends)
    assert not [i for i in range(0x800) if accepted(i) and (i >> 5) not in {GROUP_NODE, *sim.by_node}]
    assert not accepted(0x7A0)  # the vcan test's cangen flood
