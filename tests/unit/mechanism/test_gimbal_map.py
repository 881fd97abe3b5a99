"""Device attitude ↔ thruster tilt through the mounting (pure), for the default and other mountings."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tvc.config import load_config
from tvc.errors import ConfigError
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler

DEG = math.pi / 180
angle = st.floats(-25 * DEG, 25 * DEG)


def test_the_default_mounting_as_the_readme_table_says():
    m = GimbalMap((0.0, -90.0, 0.0))
    a, b = m.tilt_for(10 * DEG, 0.0)
    assert a == pytest.approx(0.0, abs=1e-12) and b == pytest.approx(10 * DEG, abs=1e-12)  # pitch up → β
    a, b = m.tilt_for(0.0, 10 * DEG)
    assert a == pytest.approx(10 * DEG, abs=1e-12) and b == pytest.approx(0.0, abs=1e-12)  # yaw right → α
    a, b = m.tilt_for(5 * DEG, -7 * DEG)
    assert math.degrees(a) == pytest.approx(-7.0, abs=0.05) and math.degrees(b) == pytest.approx(5.0, abs=0.05)
    # neutral: the propeller axis (platform normal) points aft, the force forward
    assert m.tilt_for(0.0, 0.0) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_the_force_turns_where_the_device_says_in_the_body_frame():
    m = GimbalMap((0.0, -90.0, 0.0))
    n_body = [-x for x in _body(m, *m.tilt_for(10 * DEG, 0.0))]  # the force is minus the normal
    assert n_body[2] < 0.0  # pitch up: the force has an upward (−z, FRD) component
    n_body = [-x for x in _body(m, *m.tilt_for(0.0, 10 * DEG))]
    assert n_body[1] > 0.0  # yaw right: the force points to the right (+y)


def _body(m, alpha, beta):
    n = Kinematics.normal(alpha, beta)
    return [sum(m.R[i][j] * n[j] for j in range(3)) for i in range(3)]


# the default; rolled 90° and 180° about the propeller axis; tilted 10° and turned 15°
@pytest.mark.parametrize("mount", [(0.0, -90.0, 0.0), (-90.0, 0.0, 90.0), (0.0, 90.0, 180.0), (0.0, -80.0, 15.0)])
@given(pitch=angle, yaw=angle)
def test_attitude_and_tilt_are_inverse_for_any_mounting(mount, pitch, yaw):
    m = GimbalMap(mount)
    a, b = m.tilt_for(pitch, yaw)
    p2, y2 = m.attitude_for(a, b)
    assert p2 == pytest.approx(pitch, abs=1e-9) and y2 == pytest.approx(yaw, abs=1e-9)


def test_a_mounting_rolled_by_180_degrees_about_the_propeller_axis_flips_both_axes():
    upright, flipped = GimbalMap((0.0, -90.0, 0.0)), GimbalMap((0.0, 90.0, 180.0))
    a, b = upright.tilt_for(6 * DEG, -4 * DEG)
    a2, b2 = flipped.tilt_for(6 * DEG, -4 * DEG)
    assert a2 == pytest.approx(-a, abs=1e-9) and b2 == pytest.approx(-b, abs=1e-9)


def test_rates_map_through_the_mounting():
    m = GimbalMap((0.0, -90.0, 0.0))
    da, db = m.rates_for(0.0, 0.0, 0.0, 8 * DEG)  # yaw 8°/s at neutral
    assert da == pytest.approx(8 * DEG, rel=1e-3) and db == pytest.approx(0.0, abs=1e-6)
    da, db = m.rates_for(0.0, 0.0, -3 * DEG, 0.0)
    assert da == pytest.approx(0.0, abs=1e-6) and db == pytest.approx(-3 * DEG, rel=1e-3)


@given(roll=st.floats(-3.0, 3.0), pitch=st.floats(-1.5, 1.5), yaw=st.floats(-3.0, 3.0))
def test_quaternions_round_trip(roll, pitch, yaw):
    q = quaternion_from_euler(roll, pitch, yaw)
    assert sum(x * x for x in q) == pytest.approx(1.0, abs=1e-12)
    r2, p2, y2 = euler_from_quaternion(q)
    assert (r2, p2, y2) == pytest.approx((roll, pitch, yaw), abs=1e-7)


@pytest.mark.parametrize("mount", [[0.0, 0.0, 0.0], [0.0, 90.0, 0.0], [0.0, -90.0, 180.0], [0.0, -30.0, 0.0]])
def test_a_mounting_that_does_not_point_the_propeller_aft_is_a_configuration_error(mount):
    with pytest.raises(ConfigError, match=r"mavlink.mount_rpy_deg: .* from aft; it must be within 45°"):
        load_config(overrides={"mavlink": {"mount_rpy_deg": mount}})


@pytest.mark.parametrize("mount", [[-90.0, 0.0, 90.0], [0.0, 90.0, 180.0], [0.0, -80.0, 15.0]])
def test_mountings_with_the_propeller_aft_load(mount):
    assert load_config(overrides={"mavlink": {"mount_rpy_deg": mount}}).mavlink.mount_rpy_deg == tuple(mount)
