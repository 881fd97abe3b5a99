import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvc.errors import ForwardKinematicsError, InputError
from tvc.mechanism.kinematics import Kinematics, parasitic_gamma, tilt_angle_rad

# mechanism.md, reference values (h = 330 mm)
IK_REFERENCE = {
    (0.0, 0.0): (322.490309931942, 322.490309931942, 322.490309931942),
    (10.0, 0.0): (312.332702344587, 327.660164395752, 327.660164395752),
    (0.0, 10.0): (322.434096105175, 313.656553078488, 331.556788495328),
    (15.0, 15.0): (307.860560874504, 316.414707631069, 343.978916394031),
    (20.0, -20.0): (303.785527752268, 350.963983013386, 314.135610890165),
}

tilt = st.floats(min_value=-math.radians(20), max_value=math.radians(20), allow_nan=False)


@pytest.mark.parametrize("angles,legs", IK_REFERENCE.items())
def test_inverse_matches_reference_values(kin, angles, legs):
    pose = kin.inverse(math.radians(angles[0]), math.radians(angles[1]))
    assert pose.legs_mm == pytest.approx(legs, abs=1e-9)


@pytest.mark.parametrize("angles,legs", IK_REFERENCE.items())
def test_forward_recovers_reference_tilts(kin, angles, legs):
    sol = kin.forward(legs)
    assert math.degrees(sol.pose.alpha_rad) == pytest.approx(angles[0], abs=1e-8)
    assert math.degrees(sol.pose.beta_rad) == pytest.approx(angles[1], abs=1e-8)
    assert sol.pose.p_mm[2] == pytest.approx(330.0, abs=1e-7)
    assert sol.residual_mm < 1e-8
    assert sol.branch == "home"


def test_joint_angles_at_home(kin):
    ja = kin.joint_angles(kin.home)
    assert ja.revolute_deg == pytest.approx((82.875,) * 3, abs=1e-3)
    assert ja.spherical_deg == pytest.approx((7.125,) * 3, abs=1e-3)


def test_jacobian_at_home_matches_reference(kin):
    ref = [[-60, 0, 1], [30, -51.96, 1], [30, 51.96, 1]]
    J = kin.jacobian(0.0, 0.0)
    for row, ref_row in zip(J, ref):
        assert row == pytest.approx([0.992278 * v for v in ref_row], rel=2e-4, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(tilt, tilt)
def test_legs_stay_in_their_radial_planes(kin, a, b):
    pose = kin.inverse(a, b)
    for C, t in zip(pose.joints_mm, kin.t):
        assert abs(C[0] * t[0] + C[1] * t[1]) < 1e-9
    R = pose.R
    assert R[0][1] == pytest.approx(R[1][0], abs=1e-12)
    assert pose.gamma_rad == pytest.approx(math.atan(math.sin(a) * math.sin(b) / (math.cos(a) + math.cos(b))), abs=1e-12)


def test_parasitic_motion_bounds_over_20_degrees(kin):
    grid = [math.radians(x) for x in range(-20, 21)]
    g = max(abs(parasitic_gamma(a, b)) for a in grid for b in grid)
    px = max(abs(kin.inverse(a, b).p_mm[0]) for a in grid for b in grid)
    py = max(abs(kin.inverse(a, b).p_mm[1]) for a in grid for b in grid)
    assert math.degrees(g) == pytest.approx(3.56, abs=0.01)
    assert px == pytest.approx(3.50, abs=0.01)
    assert py == pytest.approx(1.81, abs=0.01)


@settings(max_examples=300, deadline=None)
@given(tilt, tilt, st.floats(min_value=320.0, max_value=340.0))
def test_fk_of_ik_is_identity_cold_and_warm(kin, a, b, h):
    pose = kin.inverse(a, b, h)
    cold = kin.forward(pose.legs_mm)
    warm = kin.forward(pose.legs_mm, guess_rad=kin.forward(kin.inverse(a * 0.98, b * 0.98, h).legs_mm).leg_angles_rad)
    for sol in (cold, warm):
        assert sol.pose.alpha_rad == pytest.approx(a, abs=1e-9)
        assert sol.pose.beta_rad == pytest.approx(b, abs=1e-9)
        assert sol.pose.gamma_rad == pytest.approx(pose.gamma_rad, abs=1e-9)
        assert sol.pose.p_mm == pytest.approx(pose.p_mm, abs=1e-7)
        assert sol.residual_mm < 1e-6
    assert warm.iterations <= 6


@settings(max_examples=300, deadline=None)
@given(*(st.floats(min_value=310.0, max_value=340.0),) * 3)
def test_ik_of_fk_is_identity(kin, l1, l2, l3):
    sol = kin.forward((l1, l2, l3))
    back = kin.inverse(sol.pose.alpha_rad, sol.pose.beta_rad, sol.pose.p_mm[2])
    assert back.legs_mm == pytest.approx((l1, l2, l3), abs=1e-7)
    assert back.p_mm == pytest.approx(sol.pose.p_mm, abs=1e-7)


# leg angles of the other assembly modes for the home leg lengths, found by a random search
OTHER_MODES_RAD = [(2.0899, 2.0899, 2.0899), (1.6952, 2.2182, 1.6952), (2.0899, 1.5416, 2.0899)]


@pytest.mark.parametrize("guess", OTHER_MODES_RAD)
def test_warm_start_on_another_mode_still_returns_the_home_branch(kin, guess):
    t, res, _ = kin._newton(kin.home.legs_mm, guess, 1e-9, 50)
    assert res < 1e-6  # the guess really is another assembly mode
    z = sum(kin.hr_mm + L * math.sin(x) for L, x in zip(kin.home.legs_mm, t)) / 3
    assert z < 315.0
    sol = kin.forward(kin.home.legs_mm, guess_rad=guess)
    assert sol.pose.p_mm[2] == pytest.approx(330.0, abs=1e-7)
    assert abs(sol.pose.alpha_rad) < 1e-9 and abs(sol.pose.beta_rad) < 1e-9


@pytest.mark.parametrize(
    "legs", [(100.0, 500.0, 300.0), (200.0, 200.0, 500.0), (310.0, 340.0, 10.0), (1e300, 1e300, 1e300), (1e6, 1e6, 1e6 + 1.0)]
)
def test_lengths_no_mode_fits_raise_with_residual(kin, legs):
    with pytest.raises(ForwardKinematicsError) as info:  # huge lengths too: the continuation's steps are bounded
        kin.forward(legs)
    assert any(why in str(info.value) for why in ("home branch", "upright", "no pose has them"))


def test_lengths_that_differ_by_more_than_the_joint_spacing_allows_are_refused_before_solving(kin):
    spread_mm = math.sqrt(3.0) * (kin.r1_mm + kin.r2_mm)
    with pytest.raises(ForwardKinematicsError, match="no pose has them"):
        kin.forward((320.0, 320.0 + spread_mm + 0.01, 320.0))
    kin.forward(kin.legs(0.3, -0.2))  # a real pose is well inside that spread


@pytest.mark.parametrize("legs", [(math.nan, 320.0, 320.0), (320.0, math.inf, 320.0), (-1.0, 320.0, 320.0), (320.0, 320.0)])
def test_bad_leg_input_is_rejected(kin, legs):
    with pytest.raises(InputError):
        kin.forward(legs)


def test_non_finite_tilt_is_rejected(kin):
    with pytest.raises(InputError):
        kin.inverse(math.nan, 0.0)


@settings(max_examples=200, deadline=None)
@given(tilt, tilt)
def test_jacobian_matches_finite_differences(kin, a, b):
    J = kin.jacobian(a, b)
    eps = 1e-6
    h = kin.h_mm
    for col, (da, db, dh) in enumerate(((eps, 0, 0), (0, eps, 0), (0, 0, eps))):
        up = kin.inverse(a + da, b + db, h + dh).legs_mm
        dn = kin.inverse(a - da, b - db, h - dh).legs_mm
        for i in range(3):
            assert J[i][col] == pytest.approx((up[i] - dn[i]) / (2 * eps), rel=1e-6, abs=1e-6)


def test_jacobian_is_well_conditioned_over_20_degrees(kin):
    import numpy as np

    worst = 0.0
    for a in np.radians(np.linspace(-20, 20, 21)):
        for b in np.radians(np.linspace(-20, 20, 21)):
            J = np.array(kin.jacobian(float(a), float(b)))
            J[:, :2] /= kin.r2_mm
            worst = max(worst, np.linalg.cond(J))
    home = np.array(kin.jacobian(0.0, 0.0))
    home[:, :2] /= kin.r2_mm
    assert np.linalg.cond(home) == pytest.approx(1.41, abs=0.01)
    assert worst == pytest.approx(1.80, abs=0.01)


@settings(max_examples=200, deadline=None)
@given(tilt, tilt)
def test_thrust_direction_round_trip(a, b):
    n = Kinematics.normal(a, b)
    assert math.sqrt(sum(v * v for v in n)) == pytest.approx(1.0, abs=1e-12)
    assert math.acos(n[2]) == pytest.approx(tilt_angle_rad(a, b), abs=1e-9)
    a2, b2 = Kinematics.tilt_for_direction(n)
    assert (a2, b2) == pytest.approx((a, b), abs=1e-9)


def test_direction_pointing_backwards_is_rejected():
    with pytest.raises(InputError):
        Kinematics.tilt_for_direction((0.0, 1.0, -0.1))


@settings(max_examples=300, deadline=None)
@given(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(250.0, 400.0))
def test_leg_lengths_alone_equal_the_inverse_kinematics(kin, a, b, h):
    assert kin.leg_lengths_mm(a, b, h) == pytest.approx(kin.inverse(a, b, h).legs_mm, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.one_of(st.none(), st.floats(250.0, 400.0)))
def test_legs_are_the_inverse_kinematics_lengths_bit_for_bit(kin, a, b, h):
    """``legs`` (the controller's every tick) skips the pose: the same floats as ``inverse``, not close ones."""
    assert kin.legs(a, b, h) == kin.inverse(a, b, h).legs_mm


def test_legs_refuse_a_non_finite_tilt(kin):
    with pytest.raises(InputError):
        kin.legs(0.0, math.inf)
