"""Thrust and lateral-load estimation (tvc.control.load_estimator) against the simulator in virtual time."""

import math

import numpy as np
import pytest

from tests.support.response import duct_rig, mismatch
from tvc.control.load_estimator import LoadEstimator
from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle


def circle_estimates(seconds: float = 4.0, **overrides):
    """The 14° circle with duct loads at 2.5 m/s; the estimator fed each tick with the FK pose and the measured forces."""
    rig = duct_rig(**overrides).active()
    est = LoadEstimator(rig.cfg)
    out = []
    for _ in range(round(seconds * rig.cfg.control.rate_hz)):
        a, b = paper_circle(rig.now_ns / 1e9)
        s = rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.7 * a, 0.7 * b)).status
        e = s.estimate
        r = est.add(rig.now_ns, math.radians(e.alpha_deg), math.radians(e.beta_deg), e.p_mm[2], tuple(s.forces_n))
        if r is not None:
            out.append(r)
    return rig, out


@pytest.mark.parametrize("thrust_n", [120.0, 200.0])
def test_thrust_and_lateral_load_while_circling_with_duct_loads(thrust_n, capsys):
    _, estimates = circle_estimates(platform={"thrust_n": thrust_n})
    after = [r for r in estimates if r.stamp_ns > 0.3e9 + estimates[0].stamp_ns]
    assert 1e9 / np.diff([r.stamp_ns for r in after]).mean() == pytest.approx(50.0, rel=0.05)  # 50 Hz
    thrust = np.array([r.thrust_n for r in after])
    lateral = np.array([r.lateral_n for r in after])
    rms = float(np.sqrt(np.mean((thrust - thrust_n) ** 2)))
    with capsys.disabled():
        print(
            f"\n[report] thrust {thrust_n:g} N while circling, duct at 2.5 m/s: error RMS {rms:.2f} N, "
            f"lateral mean {lateral.mean(axis=0).round(2).tolist()} N, RMS {np.sqrt((lateral**2).mean()):.2f} N"
        )
    assert rms <= 5.0  # issue 16.3's goal with the model matched
    assert np.abs(lateral.mean(axis=0)).max() <= 1.0 and np.sqrt((lateral**2).mean()) <= 5.0  # the duct model explains it


def test_the_uncertainty_matches_the_scatter_with_a_noisy_force_sensor():
    _, estimates = circle_estimates(3.0, sim={"mismatch": {"force_noise_n": 2.0}})
    after = [r for r in estimates if r.stamp_ns > 0.6e9 + estimates[0].stamp_ns]  # past the circle's first transient
    thrust = np.array([r.thrust_n for r in after])
    sigma = np.mean([r.thrust_sigma_n for r in after])
    assert abs(thrust.mean() - 200.0) <= 2.0
    assert 0.5 * sigma <= thrust.std() <= 2.0 * sigma  # the reported σ is the scatter's, within a factor of 2
    assert np.mean([r.force_residual_n for r in after]) == pytest.approx(2.0, rel=0.5)


def test_bad_samples_are_skipped():
    rig = duct_rig().active()
    est = LoadEstimator(rig.cfg)
    assert est.add(0, math.nan, 0.0, 330.0, (98.0, 98.0, 98.0)) is None
    assert est.add(0, 0.0, 0.0, 330.0, (math.inf, 98.0, 98.0)) is None
    assert not est.samples


def thrust_profile_errors(rig, est: LoadEstimator) -> tuple[float, float]:
    """Issue 16.3's profile: 0 → 100 → 200 N in steps, then a ramp back to 0, while circling with duct loads;
    the thrust error RMS from 0.3 s after each step, and over the ramp."""
    start = rig.now_ns

    def thrust_at(t_s: float) -> float:
        if t_s < 3.0:
            return 100.0 * (t_s // 1.0)  # steps at 1 s and 2 s
        return max(0.0, 200.0 * (1.0 - (t_s - 3.0) / 1.5))  # then down to 0 in 1.5 s

    errors_after_step, errors_ramp = [], []
    for _ in range(round(5.0 * rig.cfg.control.rate_hz)):
        t_s = (rig.now_ns - start) / 1e9
        rig.sim.set_thrust(thrust_at(t_s))
        a, b = paper_circle(rig.now_ns / 1e9)
        s = rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.7 * a, 0.7 * b)).status
        e = s.estimate
        r = est.add(rig.now_ns, math.radians(e.alpha_deg), math.radians(e.beta_deg), e.p_mm[2], tuple(s.forces_n))
        if r is None:
            continue
        at = (r.stamp_ns - start) / 1e9  # the estimate is for its window's centre
        error = r.thrust_n - thrust_at(at)
        if at < 3.0 and at % 1.0 >= 0.3 and at >= 1.0:
            errors_after_step.append(error)
        elif at >= 3.3:
            errors_ramp.append(error)
    assert len(errors_after_step) > 40 and len(errors_ramp) > 40
    return float(np.sqrt(np.mean(np.square(errors_after_step)))), float(np.sqrt(np.mean(np.square(errors_ramp))))


def test_thrust_steps_and_a_ramp_while_circling(capsys):
    rig = duct_rig().active()
    step_rms, ramp_rms = thrust_profile_errors(rig, LoadEstimator(rig.cfg))
    with capsys.disabled():
        print(f"\n[report] thrust steps 0/100/200 N: error RMS {step_rms:.2f} N from 0.3 s after each; ramp {ramp_rms:.2f} N")
    assert step_rms <= 5.0 and ramp_rms <= 5.0


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["heavier", "lighter"])
def test_after_a_tare_the_thrust_is_within_10_n_with_the_plant_off_the_model(sign, capsys):
    """Issue 16.2's wrong model (weights ±20 % lie along the thrust axis, a sensor bias): a tare at rest with the
    propeller stopped (thrust 0) zeros what the model gets wrong there, and the profile stays within ≤ 10 N."""
    rig = duct_rig(sim=mismatch(sign)).active()
    rig.sim.set_thrust(0.0)
    est = LoadEstimator(rig.cfg)
    at_rest = []
    for _ in range(round(1.0 * rig.cfg.control.rate_hz)):
        s = rig.tick(Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", 0.0, 0.0)).status
        e = s.estimate
        r = est.add(rig.now_ns, math.radians(e.alpha_deg), math.radians(e.beta_deg), e.p_mm[2], tuple(s.forces_n))
        if r is not None:
            at_rest.append(r)
    untared = float(np.mean([r.thrust_n for r in at_rest[-20:]]))
    zero = est.zero_from(at_rest[-20:])
    untared_rms = thrust_profile_errors(rig, LoadEstimator(rig.cfg)) if sign > 0 else None
    step_rms, ramp_rms = thrust_profile_errors(rig, est)
    with capsys.disabled():
        print(
            f"\n[report] thrust with the plant off the model ({sign:+g}): {untared:.1f} N read at rest with thrust 0, "
            f"tare {np.round(zero, 1)} N; then steps {step_rms:.2f} N RMS, ramp {ramp_rms:.2f} N"
            + ("" if untared_rms is None else f" (untared: {untared_rms[0]:.1f}, {untared_rms[1]:.1f} N)")
        )
    assert abs(untared) > 10.0  # without it the goal is missed
    assert step_rms <= 10.0 and ramp_rms <= 10.0


@pytest.mark.parallel
def test_estimates_come_at_their_rate_from_ticks_that_jitter():
    """Issue 25: the service's ticks come a little late now and then; the estimates stay at 50 Hz (they were made
    a period after the tick that made the last, and a jitter of a fraction of a tick made 43.5-44 of them a second)."""
    from tvc.config import load_config

    est = LoadEstimator(load_config())
    rng = np.random.default_rng(25)
    due = [
        t for k in range(2000) if est.push((t := k * 5_000_000 + int(rng.uniform(0, 1.5e6))), 0.0, 0.0, 320.0, (1.0, 2.0, 3.0))
    ]
    assert 495 <= len(due) <= 501  # 10 s at 50 Hz
    gaps = np.diff(due) / 1e6
    assert gaps.min() >= 13.5 and gaps.max() <= 26.5  # one tick either way, never a burst
