"""firmware_sim's loads (issue 16.3/16.4): a lateral force at the duct, friction per leg, the thrust profile, the frames."""

import json
import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from firmware_sim.inputs import SimInputs, ThrustProfile, ThrustProfileError, parse_extra_load
from firmware_sim.plant import ExtraLoads, ExtraLoadsError
from firmware_sim.sim import Frame, Simulator
from tvc.config import load_config
from tvc.mechanism.dynamics import Dynamics
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import (
    GROUP_NODE,
    Action,
    Codec,
    Control,
    FaultMode,
    GroupTarget,
    SimFault,
    SimLoad,
    SimLoadQuantity,
)

pytestmark = pytest.mark.parallel  # offline or virtual time: ./test runs it beside others

MS = 1_000_000
RAMP_MM_S = 5.0  # 15 mm in the 3 s ramp: inside the stroke both ways from home (322.5 mm, stroke 300-340)


class Legs:
    """The simulator with its PID following group targets every 5 ms, in virtual time; records the plant."""

    def __init__(self, extra: ExtraLoads | None = None):
        self.cfg = load_config()
        self.sim = Simulator(self.cfg)
        self.codec = Codec.from_file()
        self.kin = Kinematics(self.cfg.geometry)
        self.home = np.array(self.kin.legs(0.0, 0.0))
        self.counter = 0
        self.sim.advance(300 * MS)
        self._send(Control(GROUP_NODE, Action.ENABLE))
        if extra is not None:
            self.sim.set_extra_loads(extra)

    def _send(self, msg):
        self.sim.receive(Frame(*self.codec.encode(msg)))

    def run(self, seconds, target):
        """``target``: the three lengths (mm) as a function of the time (s) from now; (t, legs, L̇, F) per ms."""
        t0 = self.sim.now_ns
        rows = []
        while self.sim.now_ns < t0 + seconds * 1e9:
            t = (self.sim.now_ns - t0) / 1e9
            if (self.sim.now_ns // MS) % 5 == 0:
                self._send(GroupTarget(tuple(float(x) for x in target(t)), self.counter % 256))
                self.counter += 1
            self.sim.step()
            p = self.sim.plant
            rows.append((t, p.legs_mm.copy(), p.leg_velocities_mms.copy(), p.forces_n.copy()))
        return rows

    def pose(self):
        s = self.kin.forward(tuple(self.sim.plant.legs_mm))
        return np.array([s.pose.alpha_rad, s.pose.beta_rad, s.pose.p_mm[2] * 1e-3])


def ramp(legs, direction=1.0, seconds=3.0, hold_s=1.0):
    """Hold home 1 s, then all legs out (or in) at RAMP_MM_S: the rows at steady speed (from 1 s into the ramp)."""
    start = legs.home.copy()
    rows = legs.run(hold_s + seconds, lambda t: start + direction * RAMP_MM_S * max(0.0, t - hold_s))
    return [r for r in rows if hold_s + 1.0 <= r[0] <= hold_s + seconds]


def mean_force(rows, leg):
    return float(np.mean([r[3][leg] for r in rows]))


def test_extra_loads_are_validated():
    with pytest.raises(ExtraLoadsError, match="coulomb_n"):
        ExtraLoads(coulomb_n=(0.0, -1.0, 0.0))
    with pytest.raises(ExtraLoadsError, match="lateral_n"):
        ExtraLoads(lateral_n=(float("nan"), 0.0))
    with pytest.raises(ExtraLoadsError, match="viscous_nsm"):
        ExtraLoads(viscous_nsm=(1.0, 2.0))  # type: ignore[arg-type]
    with pytest.raises(ExtraLoadsError, match="at most 10000"):
        ExtraLoads(lateral_n=(0.0, -2e4))
    with pytest.raises(ExtraLoadsError, match="at most 1e"):
        ExtraLoads(viscous_nsm=(0.0, 0.0, 3.4e38))
    assert not ExtraLoads().has_friction and ExtraLoads(viscous_nsm=(0.0, 200.0, 0.0)).has_friction


@pytest.mark.parametrize("lateral", [(40.0, 0.0), (0.0, -30.0), (20.0, 25.0)])
def test_a_lateral_load_at_the_duct_changes_the_static_forces_as_the_jacobian_predicts(lateral):
    clean, loaded = Legs(), Legs(ExtraLoads(lateral_n=lateral))
    for legs in (clean, loaded):
        legs.run(4.0, lambda t, h=legs.home: h)
    q = loaded.pose()
    dyn = Dynamics(loaded.cfg)
    R = dyn.state(q).R
    Q_lat = dyn.point_forces(q, (("duct_cp", lateral[0] * R[:, 0] + lateral[1] * R[:, 1]),))[:, 0]
    predicted = -np.linalg.solve(dyn.leg_jacobian(q).T, Q_lat)  # J_Lᵀ·ΔF + Q_lat = 0
    measured = loaded.sim.plant.forces_n - clean.sim.plant.forces_n
    print(f"[report] lateral {lateral} N: ΔF measured {np.round(measured, 2)} predicted {np.round(predicted, 2)} N")
    assert np.abs(predicted).max() > 5.0  # the load is felt
    assert measured == pytest.approx(predicted, abs=0.3)
    assert loaded.sim.plant.holding_forces_n() - clean.sim.plant.holding_forces_n() == pytest.approx(predicted, abs=0.3)


def test_viscous_friction_on_leg_2_adds_c_times_velocity_to_its_force_in_a_ramp():
    c = 2000.0
    rows_clean = ramp(Legs())
    rubbing = Legs(ExtraLoads(viscous_nsm=(0.0, c, 0.0)))
    rows = ramp(rubbing)
    v = float(np.mean([r[2][1] for r in rows])) * 1e-3
    added = mean_force(rows, 1) - mean_force(rows_clean, 1)
    print(f"[report] viscous {c:.0f} N·s/m on leg 2 at {v * 1e3:.2f} mm/s: +{added:.2f} N (c·v = {c * v:.2f} N)")
    assert v * 1e3 == pytest.approx(RAMP_MM_S, rel=0.15)  # the PI loop still recovers the ramp's start: 5.4 mm/s
    assert added == pytest.approx(c * v, abs=0.5)
    for leg in (0, 2):
        assert mean_force(rows, leg) == pytest.approx(mean_force(rows_clean, leg), abs=0.5)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_coulomb_friction_adds_plus_or_minus_f_at_constant_speed(direction):
    fc = 30.0
    clean = ramp(Legs(), direction)
    rub = ramp(Legs(ExtraLoads(coulomb_n=(fc, 0.0, 0.0))), direction)
    added = mean_force(rub, 0) - mean_force(clean, 0)
    v = float(np.mean([r[2][0] for r in rub]))
    print(f"[report] Coulomb {fc:.0f} N on leg 1 at {v:.2f} mm/s: {added:+.2f} N")
    assert v == pytest.approx(direction * RAMP_MM_S, rel=0.15)
    assert all(r[2][0] * direction > 1.0 for r in rub)  # sliding all along: the friction is ∓F_c
    assert added == pytest.approx(direction * fc, abs=0.5)
    assert mean_force(rub, 1) == pytest.approx(mean_force(clean, 1), abs=0.5)


def test_coulomb_friction_at_rest_sticks_without_chatter():
    """At rest the friction carries what it can (stiction): the leg stays put and its force does not flip ±F_c."""
    fc = 30.0
    legs = Legs(ExtraLoads(coulomb_n=(0.0, 0.0, fc)))
    start = legs.home.copy()
    legs.run(3.0, lambda t: start + RAMP_MM_S * min(t, 1.0))  # out 5 mm, then hold
    rows = legs.run(2.0, lambda t: start + RAMP_MM_S)
    v = np.array([r[2][2] for r in rows])
    f = np.array([r[3][2] for r in rows])
    steps = np.abs(np.diff(f))
    error = abs(rows[-1][1][2] - (start[2] + RAMP_MM_S))
    print(
        f"[report] Coulomb {fc:.0f} N at rest: |L̇| max {np.abs(v).max():.4f} mm/s, "
        f"force steps max {steps.max():.3f} N, error {error:.3f} mm"
    )
    assert np.abs(v).max() < 0.05
    assert steps.max() < 0.1 * 2 * fc  # a chattering sign(L̇) would jump by 2·F_c = 60 N; the PID's noise makes ~1 N
    assert error < 0.5  # the friction holds the leg within what the PID's proportional term cannot overcome


# ---------------------------------------------------------------------- the thrust profile and its text forms


def test_thrust_profile_steps_and_ramps():
    p = ThrustProfile.parse("0:0, 2:100, 4:200, 5:200, 6.5:50:ramp")
    assert [p.thrust_at(t) for t in (0.0, 1.99, 2.0, 3.9, 4.0, 5.0, 5.75, 6.5, 100.0)] == pytest.approx(
        [0.0, 0.0, 100.0, 100.0, 200.0, 200.0, 125.0, 50.0, 50.0]
    )
    assert ThrustProfile.parse("1:80").thrust_at(0.5) is None  # before the first point: the configured thrust
    assert p.text() == "0:0,2:100,4:200,5:200,6.5:50:ramp" and ThrustProfile.parse(p.text()) == p


@pytest.mark.parametrize(
    "text,why",
    [
        ("", "expected TIME:THRUST"),
        ("0:0,2", "'2': expected TIME:THRUST"),
        ("0:0,2:x", "not numbers"),
        ("0:0,2:100:step", "expected TIME:THRUST"),
        ("2:0,1:100", "times must increase"),
        ("0:0:ramp", "cannot be a ramp"),
        ("-1:0", "times >= 0"),
        ("0:nan", "finite"),
        ("0:0,1:2e4", "beyond ±10000 N"),
    ],
)
def test_a_bad_thrust_profile_names_the_expected_form(text, why):
    with pytest.raises(ThrustProfileError, match=why) as info:
        ThrustProfile.parse(text)
    assert "TIME:THRUST[:ramp]" in str(info.value)


def test_extra_load_items_combine_and_bad_ones_name_the_form():
    e = parse_extra_load("viscous:2:200", parse_extra_load("coulomb:1:30", parse_extra_load("lateral:20:-5")))
    assert e == ExtraLoads(lateral_n=(20.0, -5.0), coulomb_n=(30.0, 0.0, 0.0), viscous_nsm=(0.0, 200.0, 0.0))
    options = SimInputs(ThrustProfile.parse("0:100,2:0:ramp"), e).text()
    assert options == "--thrust 0:100,2:0:ramp --extra-load lateral:20:-5 --extra-load coulomb:1:30 --extra-load viscous:2:200"
    for bad in ("lateral:20", "coulomb:4:30", "viscous:0:10", "coulomb:1:-3", "drag:1:2", "lateral:a:b"):
        with pytest.raises(ExtraLoadsError, match="lateral:FI:FJ"):
            parse_extra_load(bad)


def test_a_thrust_profile_drives_the_plant_and_a_set_thrust_ends_it():
    sim = Simulator(load_config())
    sim.advance(100 * MS)
    start = sim.now_ns
    sim.set_thrust_profile(ThrustProfile.parse("0:0,0.2:100,0.4:200,0.6:0:ramp"))
    seen = []
    for t_s in (0.1, 0.25, 0.45, 0.5, 0.7):
        sim.advance(start + int(t_s * 1e9))
        seen.append(sim.plant.thrust_n)
    assert seen == pytest.approx([0.0, 100.0, 150.0, 100.0, 0.0], abs=1.5)  # applied every step: ≤ 1 ms late
    sim.set_thrust(150.0)
    sim.advance(sim.now_ns + 100 * MS)
    assert sim.plant.thrust_n == 150.0


def test_onsets_apply_extra_loads_and_thrust_at_their_time_from_the_command_line():
    """Issue 25's onsets: ``ITEM@T`` is laid over the plant's loads T s after the start; a thrust profile ``@T`` starts
    then. The same parser serves ``python -m firmware_sim``, ``tvc sim`` and ``tvc run --with-sim``."""
    from firmware_sim.cli import build_parser, sim_inputs

    args = build_parser().parse_args(
        ["--extra-load", "lateral:-20:-15@0.4", "--extra-load", "coulomb:2:35@0.2", "--extra-load", "viscous:1:200",
         "--extra-load", "coulomb:2:0@0.6", "--thrust", "0:50,0.2:100@0.3"]
    )  # fmt: skip
    inputs = sim_inputs(args)
    assert inputs.extra == ExtraLoads(viscous_nsm=(200.0, 0.0, 0.0))
    assert inputs.later == ((0.2, "coulomb:2:35"), (0.4, "lateral:-20:-15"), (0.6, "coulomb:2:0"))
    assert inputs.text() == (
        "--thrust 0.3:50,0.5:100 --extra-load viscous:1:200 --extra-load coulomb:2:35@0.2 "
        "--extra-load lateral:-20:-15@0.4 --extra-load coulomb:2:0@0.6"
    )
    sim = Simulator(load_config())
    sim.advance(100 * MS)
    start, thrust0 = sim.now_ns, sim.plant.thrust_n
    sim.apply_inputs(inputs)
    seen = []
    for t_s in (0.15, 0.25, 0.35, 0.45, 0.55, 0.65):
        sim.advance(start + int(t_s * 1e9))
        seen.append((sim.plant.extra, sim.plant.thrust_n))
    v = (200.0, 0.0, 0.0)
    assert seen == [
        (ExtraLoads(viscous_nsm=v), thrust0),  # before its onset the profile leaves the configured thrust
        (ExtraLoads(coulomb_n=(0.0, 35.0, 0.0), viscous_nsm=v), thrust0),
        (ExtraLoads(coulomb_n=(0.0, 35.0, 0.0), viscous_nsm=v), 50.0),
        (ExtraLoads(lateral_n=(-20.0, -15.0), coulomb_n=(0.0, 35.0, 0.0), viscous_nsm=v), 50.0),
        (ExtraLoads(lateral_n=(-20.0, -15.0), coulomb_n=(0.0, 35.0, 0.0), viscous_nsm=v), 100.0),
        (ExtraLoads(lateral_n=(-20.0, -15.0), viscous_nsm=v), 100.0),  # a later item replaces the same component
    ]
    # each onset on the simulator's own clock, for the runner's ``extra_load_applied`` event (issue 25.2's bench)
    at = [(round((ns - start) / 1e9, 3), item) for ns, item in sim.applied]
    assert at == [(0.2, "coulomb:2:35"), (0.4, "lateral:-20:-15"), (0.6, "coulomb:2:0")]


@pytest.mark.parametrize(
    "text,why", [("lateral:20:0@x", "is not a number"), ("coulomb:1:30@-1", "must be finite and >= 0"), ("lateral:1@2", "FI:FJ")]
)
def test_a_bad_onset_names_the_form(text, why):
    from firmware_sim.inputs import extra_load_onset

    with pytest.raises(ExtraLoadsError, match=why) as info:
        parse_extra_load(extra_load_onset(text)[0])
    assert "@ONSET" in str(info.value)
    if why != "FI:FJ":
        with pytest.raises(ThrustProfileError, match=why):
            ThrustProfile.parse("0:100@" + text.partition("@")[2])
    assert ThrustProfile.parse("0:0,2:100@5") == ThrustProfile.parse("5:0,7:100")


# ---------------------------------------------------------------------- the simulator-only frames


def test_sim_load_frames_set_the_thrust_and_the_lateral_load():
    legs = Legs()
    legs.run(3.0, lambda t: legs.home)
    before = legs.sim.plant.forces_n.copy()
    legs._send(SimLoad(SimLoadQuantity.THRUST, 100.0))
    legs._send(SimLoad(SimLoadQuantity.LATERAL_I, 25.0))
    legs._send(SimLoad(SimLoadQuantity.LATERAL_J, -10.0))
    legs.run(3.0, lambda t: legs.home)
    p = legs.sim.plant
    assert p.thrust_n == 100.0 and p.extra.lateral_n == (25.0, -10.0)
    q = legs.pose()
    dyn = Dynamics(legs.cfg)
    R = dyn.state(q).R
    A = dyn.point_forces(q, (("P", legs.cfg.platform.thrust_sign * R[:, 2]), ("duct_cp", R[:, 0]), ("duct_cp", R[:, 1])))
    predicted = -np.linalg.solve(dyn.leg_jacobian(q).T, A @ np.array([100.0 - 200.0, 25.0, -10.0]))
    print(f"[report] SimLoad thrust 200 → 100 N, lateral (25, -10) N: ΔF {np.round(p.forces_n - before, 2)} N")
    assert p.forces_n - before == pytest.approx(predicted, abs=0.3)


def test_sim_fault_friction_modes_act_on_the_plant_and_none_removes_them():
    legs = Legs()
    legs._send(SimFault(2, FaultMode.COULOMB_FRICTION, 30.0))
    legs._send(SimFault(3, FaultMode.VISCOUS_FRICTION, 200.0))
    legs._send(SimFault(1, FaultMode.SILENT))
    legs._send(SimFault(1, FaultMode.VISCOUS_FRICTION, 50.0))  # the injection channel reaches a silent node
    legs.sim.step()
    assert legs.sim.plant.extra == ExtraLoads(coulomb_n=(0.0, 30.0, 0.0), viscous_nsm=(50.0, 0.0, 200.0))
    assert legs.sim.nodes[1].faults.stall_limit_n is None  # a friction is the plant's, not a firmware fault
    legs._send(SimFault(2, FaultMode.NONE))
    legs._send(SimFault(3, FaultMode.COULOMB_FRICTION, -5.0))  # refused and counted; nothing else changes
    legs.sim.receive(Frame(0x07F, bytes([FaultMode.VISCOUS_FRICTION]) + struct.pack("<f", math.nan)))  # NaN on node 3
    legs._send(SimFault(3, FaultMode.COULOMB_FRICTION, 3.4e38))
    legs._send(SimLoad(SimLoadQuantity.THRUST, -3.4e38))
    legs._send(SimLoad(SimLoadQuantity.LATERAL_I, 1e5))
    legs.sim.step()
    assert legs.sim.plant.extra == ExtraLoads(viscous_nsm=(50.0, 0.0, 200.0))
    assert legs.sim.plant.thrust_n == legs.cfg.platform.thrust_n
    assert legs.sim.bad_sim_inputs == 5


def test_a_malformed_sim_load_frame_is_counted_by_no_one_and_changes_nothing():
    legs = Legs()
    legs.sim.receive(Frame(0x01E, bytes.fromhex("010000c07f")))  # NaN thrust
    legs.sim.receive(Frame(0x01E, bytes.fromhex("0100")))  # short
    legs.sim.step()
    assert legs.sim.plant.thrust_n == legs.cfg.platform.thrust_n
    assert [fw.rejected for fw in legs.sim.nodes] == [2, 2, 2]  # a group frame that does not fit: every node counts it


# ---------------------------------------------------------------------- the command line


def _cli(*args):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "args,expected",
    [
        (("--thrust", "0:0,2"), "TIME:THRUST[:ramp]"),
        (("--thrust", "3:0,1:100"), "times must increase"),
        (("--extra-load", "coulomb:4:30"), "lateral:FI:FJ"),
        (("--extra-load", "viscous:1:-2"), "friction must be >= 0"),
        (("--extra-load", "coulomb:2:35@soon"), "onset 'soon' is not a number"),
        (("--thrust", "0:100@-3"), "must be finite and >= 0"),
        (("--fault", "2:coulomb_friction:-1"), "friction must be >= 0"),
    ],
)
def test_bad_simulator_inputs_on_the_command_line_name_the_expected_form(args, expected):
    r = _cli("-m", "firmware_sim", "--offline", "--duration-s", "0.1", *args)
    assert r.returncode == 2 and expected in r.stderr, r.stderr


def test_tvc_run_refuses_simulator_inputs_without_the_simulator():
    r = _cli("-m", "tvc", "run", "--no-mavlink", "--thrust", "0:100", "--duration-s", "0.1")
    assert r.returncode == 2 and "need --with-sim" in r.stderr


def test_the_offline_simulator_flies_with_a_thrust_profile_and_extra_loads():
    r = _cli(
        "-m", "tvc", "sim", "--offline", "--duration-s", "1", "--thrust", "0:0,1:100:ramp",
        "--extra-load", "lateral:20:0", "--extra-load", "viscous:2:200@0.5",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["length_error_rms_mm"] < 5.0
