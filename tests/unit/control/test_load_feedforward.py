"""The load feedforward (tvc.control.feedforward) against the simulator in virtual time, the paper's gains in the firmware.

Goals (issue 16.1): steps of 5-20° overshoot by ≤ 0.3° and settle within 0.2° by 0.25 s after the limited setpoint
arrives; a rate stream into the reach's edge passes it by ≤ 0.3°; the 14° circle at 1 rad/s with duct loads at
2.5 m/s tracks to ≤ 0.08° RMS. With the plant off the model (16.2: ``sim.mismatch``) within twice those bounds.
"""

import math

import numpy as np
import pytest

from firmware_sim.plant import plant_config
from tests.support import response
from tests.support.response import circle_tracking, edge_excess_deg, mismatch, step_response
from tests.support.rig import Rig
from tvc.config import load_config
from tvc.control.feedforward import ActuatorGains, LoadFeedforward, load_table
from tvc.control.limiter import _axis
from tvc.control.status import GainsEvent, GainsSource, Severity, severity
from tvc.mechanism.dynamics import Dynamics
from tvc.protocol.codec import ParamAnswer, ParamId, ParamStatus

STEPS = [(5.0, 0.0), (10.0, 0.0), (15.0, 0.0), (20.0, 0.0), (0.0, 10.0), (-12.0, 0.0), (8.0, 8.0), (-6.0, -14.0)]
EDGES = [0.0, 45.0, 90.0, 180.0, 225.0]
OVERSHOOT_DEG, SETTLE_DEG, EDGE_DEG, CIRCLE_RMS_DEG = 0.3, 0.2, 0.3, 0.08
PAPER = ActuatorGains(60000.0, 40000.0, 15000.0, GainsSource.CONFIGURED)


def rig_on(**overrides):
    """The rig with the load feedforward on (the default, said here so that the tests do not depend on it)."""
    overrides.setdefault("control", {}).setdefault("load_feedforward", True)
    return Rig(**overrides)


def duct_rig(**overrides):
    overrides.setdefault("control", {}).setdefault("load_feedforward", True)
    return response.duct_rig(**overrides)


def report(capsys, text):
    with capsys.disabled():
        print(f"\n[report] {text}")


def test_steps_overshoot_at_most_0_3_deg_and_settle_within_0_2_deg_by_0_25_s(capsys):
    figures = {step: step_response(rig_on().active(), *step) for step in STEPS}
    report(
        capsys,
        "steps with the load feedforward (overshoot°, error° from 0.25 s, settling s): "
        + "; ".join(
            f"{a:g},{b:g}: {f.overshoot_deg:.3f} {f.settle_error_deg:.3f} {f.settling_time_s:.3f}"
            for (a, b), f in figures.items()
        ),
    )
    for f in figures.values():
        assert f.overshoot_deg <= OVERSHOOT_DEG
        assert f.settle_error_deg <= SETTLE_DEG


def test_driving_into_the_reach_edge_passes_it_by_at_most_0_3_deg(capsys):
    excess = {phi: edge_excess_deg(rig_on().active(), phi) for phi in EDGES}
    report(capsys, "30°/s into the reach's edge, past it by (°): " + ", ".join(f"φ {p:g}: {x:.3f}" for p, x in excess.items()))
    assert max(excess.values()) <= EDGE_DEG


def test_paper_circle_tracks_to_0_08_deg_rms_and_worse_without_the_feedforward(capsys):
    on = circle_tracking(duct_rig().active())
    off = circle_tracking(duct_rig(control={"load_feedforward": False}).active())
    report(
        capsys, f"14° circle, duct at 2.5 m/s: RMS {on[0]:.4f}° max {on[1]:.4f}° (feedforward off: {off[0]:.3f}° {off[1]:.3f}°)"
    )
    assert on[0] <= CIRCLE_RMS_DEG
    assert off[0] > 4 * on[0] and 0.12 <= off[0] <= 0.19  # without it: 0.153° RMS, measured


def test_a_50_hz_setpoint_stream_is_extrapolated_between_its_samples(capsys):
    """Held between its samples, a stream slower than the tick makes the limiter's path jerk at the stream's rate
    (0.061° RMS on this circle); extrapolated from its last change, it tracks nearly as a per-tick stream."""
    on = circle_tracking(duct_rig().active(), stream_hz=50.0)
    off = circle_tracking(duct_rig(control={"load_feedforward": False}).active(), stream_hz=50.0)
    report(capsys, f"14° circle as a 50 Hz stream: RMS {on[0]:.4f}° max {on[1]:.4f}° (feedforward off: {off[0]:.3f}°)")
    assert on[0] <= 0.03 and off[0] > 4 * on[0]


def test_steps_and_the_edge_are_worse_without_the_feedforward(capsys):
    off = {"control": {"load_feedforward": False}}
    step = step_response(rig_on(**off).active(), 10.0, 0.0)
    edge = edge_excess_deg(rig_on(**off).active(), 225.0)
    report(
        capsys,
        f"feedforward off: 10° step overshoot {step.overshoot_deg:.3f}°, error from 0.25 s {step.settle_error_deg:.3f}°, "
        f"edge at φ 225° {edge:.3f}°",
    )
    # the band measured without the feedforward (1.246°, 1.768°): worse than the goals, and no worse than it was
    assert OVERSHOOT_DEG < 1.0 <= step.overshoot_deg <= 1.5 and EDGE_DEG < 1.5 <= edge <= 2.0
    assert SETTLE_DEG < step.settle_error_deg <= 0.45  # 0.320°


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["heavier", "lighter"])
def test_goals_hold_within_twice_their_bounds_with_the_plant_off_the_model(sign, capsys):
    sim = mismatch(sign)
    steps = {step: step_response(rig_on(sim=sim).active(), *step) for step in [(10.0, 0.0), (-12.0, 0.0), (8.0, 8.0)]}
    edge = max(edge_excess_deg(rig_on(sim=sim).active(), phi) for phi in (0.0, 225.0))
    rms, _ = circle_tracking(duct_rig(sim=sim).active())
    report(
        capsys,
        f"plant {'+' if sign > 0 else '-'}20/10/30 %: overshoot max {max(f.overshoot_deg for f in steps.values()):.3f}°, "
        f"error from 0.25 s max {max(f.settle_error_deg for f in steps.values()):.3f}°, edge {edge:.3f}°, circle RMS {rms:.4f}°",
    )
    for f in steps.values():
        assert f.overshoot_deg <= 2 * OVERSHOOT_DEG and f.settle_error_deg <= 2 * SETTLE_DEG
    assert edge <= 2 * EDGE_DEG
    assert rms <= 2 * CIRCLE_RMS_DEG


def test_the_gains_are_read_from_the_actuators_at_start():
    rig = rig_on()
    for fw in rig.sim.nodes:
        fw.params[ParamId.KP] = 75000.0
    rig.active()
    reads = [r for o in rig.outputs for r in o.param_reads]
    assert sorted(reads) == sorted((n, p) for n in rig.cfg.can.node_ids for p in (ParamId.KP, ParamId.KI, ParamId.KD))
    events = [e for o in rig.outputs for e in o.events if isinstance(e, GainsEvent)]
    assert [(e.leg, e.kp, e.source) for e in events] == [(i, 75000.0, GainsSource.READ) for i in range(3)]
    assert all(severity(e) == Severity.INFO for e in events)
    assert rig.core.feedforward.gains == (ActuatorGains(75000.0, 40000.0, 15000.0, GainsSource.READ),) * 3
    out = rig.run(0.05, rig.angle(5.0, 0.0))[-1]
    assert out.status.feedforward is not None
    assert out.status.feedforward.gains_source == (GainsSource.READ,) * 3


@pytest.mark.parametrize(
    ("kp", "adopted"),
    [
        (1e-45, False),
        (3.4e38, False),
        (-3.4e38, False),
        (-0.0, False),
        (5999.0, False),
        (6000.0, True),
        (6e5, True),
        (6.1e5, False),
    ],
)
def test_a_gain_answer_outside_ten_times_the_configured_one_is_rejected_and_counted(kp, adopted):
    """A forged or corrupt ParamAnswer (the fuzzer's 1e-45 N/m once made the offsets G/Kp fill the stroke)."""
    rig = rig_on()
    for fw in rig.sim.nodes:  # the answer lies; the firmware's own Kp stays the paper's
        answer = fw._param_read

        def lying(pid, fw=fw, answer=answer):
            if pid != ParamId.KP:
                return answer(pid)
            return fw.pending.append(ParamAnswer(fw.node, pid, ParamStatus.OK, kp))

        fw._param_read = lying
    rig.active()
    expected = kp if adopted else PAPER.kp
    assert [g.kp for g in rig.core.gains] == [expected] * 3
    assert rig.bus.rejected["implausible_gain"] == (0 if adopted else 3)
    assert rig.core.feedforward.gains[0].source == (GainsSource.READ if adopted else GainsSource.CONFIGURED)
    if not adopted:  # the reads are retried, unanswered as far as the driver knows, and the fallback reported
        rig.run(3.5, rig.angle(5.0, 0.0))
        assert rig.bus.rejected["implausible_gain"] == 9 and [g.kp for g in rig.core.gains] == [PAPER.kp] * 3
        assert max(abs(x) for x in rig.run(0.3, rig.angle(5.0, 0.0))[-1].status.feedforward.offsets_mm) < 3.0


def test_gains_that_are_not_finite_or_ten_times_off_are_not_plausible():
    values = {0: PAPER.kp, 1: PAPER.ki, 2: PAPER.kd}
    for index, configured in values.items():
        assert (
            PAPER.plausible(index, configured)
            and PAPER.plausible(index, configured / 10)
            and PAPER.plausible(index, configured * 10)
        )
        assert not any(
            PAPER.plausible(index, v) for v in (math.nan, math.inf, -math.inf, configured / 10.01, configured * 10.01, 0.0)
        )
    no_kd = ActuatorGains(PAPER.kp, PAPER.ki, 0.0, GainsSource.CONFIGURED)
    assert no_kd.plausible(2, 0.0) and no_kd.plausible(2, 10.0) and not no_kd.plausible(2, 10.1) and not no_kd.plausible(2, -1.0)
    assert not ActuatorGains(0.0, 0.0, 0.0, GainsSource.CONFIGURED).plausible(0, 0.0)  # Kp 0 is never a gain to divide by


def test_unanswered_gain_reads_are_retried_then_the_configured_gains_stay():
    rig = rig_on()
    for fw in rig.sim.nodes:  # an older firmware: it does not know the gains
        fw._param_read = lambda pid, fw=fw: fw.pending.append(ParamAnswer(fw.node, pid, ParamStatus.UNKNOWN_PARAM, 0.0))
    rig.active()
    rig.run(3.5, rig.angle(5.0, 0.0))
    assert sum(1 for o in rig.outputs if o.param_reads) == 3  # 1 s apart; the fallback is reported 1 s after the last
    events = [e for o in rig.outputs for e in o.events if isinstance(e, GainsEvent)]
    assert [(e.leg, e.source, e.unanswered) for e in events] == [(None, GainsSource.CONFIGURED, (0, 1, 2))]
    assert severity(events[0]) == Severity.WARNING
    assert rig.core.feedforward.gains == (ActuatorGains.configured(rig.cfg.actuator),) * 3
    assert rig.state.value == "active"


def test_the_table_reproduces_the_model():
    cfg = load_config(overrides={"environment": {"flow_speed_ms": 2.5}})
    dyn, table = Dynamics(cfg), load_table(cfg)
    rng = np.random.default_rng(3)
    for a, b in rng.uniform(-math.radians(18), math.radians(18), (20, 2)):
        q = np.array([a, b, dyn.home_q()[2]])
        qdd = np.array([5.0, -3.0, 0.0])
        exact = np.linalg.solve(dyn.leg_jacobian(q).T, dyn.mass_matrix(q) @ qdd - dyn.generalized_loads(q))
        tabled = table.loads(a, b, (0.0, 0.0), (5.0, -3.0)).force_n
        assert np.abs(np.array(tabled) - exact).max() < 1.0  # N, of forces of ±100-400 N
        speed = table.loads(a, b, (0.4, -0.2), (0.0, 0.0)).speed_ms
        assert np.array(speed) == pytest.approx(dyn.leg_jacobian(q)[:, :2] @ np.array([0.4, -0.2]), abs=2e-5)


def test_a_change_of_load_is_carried_by_p_at_once_then_handed_to_the_firmware_integral():
    table = load_table(load_config())
    ff = LoadFeedforward(table, (PAPER,) * 3, 0.0, 10.0, 25.0, 25.0)
    ff.reset(0.0, 0.0)
    dt = 0.005
    first = ff.update(0.0, 0.0, (0.0, 0.0), dt)
    assert first.offsets_mm == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)  # at rest where it started: nothing to carry
    a = math.radians(10.0)  # held at 10°: the statics changed (F₀ was the load at neutral)
    change = np.array(table.loads(a, 0.0, (0.0, 0.0), (0.0, 0.0)).force_n) - np.array(ff.base_n)
    offsets = np.array([ff.update(a, 0.0, (0.0, 0.0), dt).offsets_mm for _ in range(round(3.0 / dt))])
    assert offsets[0] == pytest.approx(change / PAPER.kp * 1e3, rel=1e-9)  # Kp·δ = ΔF at once
    decay = math.exp(-PAPER.ki / PAPER.kp * 1.5)  # then δ decays as the firmware's integral takes the load
    assert offsets[round(1.5 / dt) - 1] == pytest.approx(offsets[0] * decay, rel=0.01)
    # the force the firmware carries, P on δ plus I on ∫δ, stays the change all along
    carried = PAPER.kp * offsets[-1] * 1e-3 + PAPER.ki * np.array(ff.integral_ms)
    assert carried == pytest.approx(change, abs=0.5)


def test_offsets_are_bounded_and_step_at_most_step_max():
    table = load_table(load_config())
    ff = LoadFeedforward(table, (PAPER,) * 3, 0.0, 100.0, 5.0, 1.0)
    ff.reset(0.0, 0.0)
    outs = [ff.update(0.0, 0.0, (1.0, 0.5), 0.005).offsets_mm for _ in range(50)]  # an acceleration of 100 rad/s²
    steps = np.abs(np.diff(np.array([(0.0, 0.0, 0.0), *outs]), axis=0))
    assert steps.max() <= 1.0 + 1e-12 and np.abs(outs).max() <= 5.0 + 1e-12
    assert np.abs(outs).max() == pytest.approx(5.0)


def test_the_limiter_brakes_in_whole_ticks_without_overshoot():
    a, v_max, dt = math.radians(300.0), math.radians(60.0), 0.005
    for target_deg in (0.3, 5.0, 10.0, 20.0):
        x = v = 0.0
        peak = 0.0
        for _ in range(400):
            x, v, _ = _axis(x, v, math.radians(target_deg), dt, v_max, a)
            peak = max(peak, x)
        assert math.degrees(peak) - target_deg < 0.002 and x == pytest.approx(math.radians(target_deg), abs=1e-12)


def test_the_mismatched_plant_and_its_force_sensor():
    cfg = load_config(overrides={"sim": mismatch(1.0)})
    p = plant_config(cfg)
    assert p.platform.weight_n == pytest.approx(120.0) and p.platform.buoyancy_n == pytest.approx(33.0)
    assert p.platform.inertia_kgm2[0] == pytest.approx(3.84) and p.actuator.moving_mass_kg == pytest.approx(0.12)
    assert p.duct.lift_coefficient[2][4] == pytest.approx(1.3 * cfg.duct.lift_coefficient[2][4])
    assert plant_config(load_config()) == load_config()
    rig = rig_on(sim=mismatch(1.0)).active()
    rig.run(0.5, rig.angle(0.0, 0.0))
    error = []
    for _ in range(300):
        reported = rig.tick(rig.angle(0.0, 0.0)).status.forces_n
        error.append(np.array(reported) - rig.sim.plant.forces_n)  # at rest: the force changes little in a tick
    assert np.mean(error, axis=0) == pytest.approx([6.0, -4.0, 3.0], abs=0.4)
    assert np.std(error, axis=0) == pytest.approx([2.0, 2.0, 2.0], abs=0.3)
