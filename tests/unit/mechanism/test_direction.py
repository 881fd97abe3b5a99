"""Any thrust direction, on the whole sphere, maps to a tilt or to a refusal, never to a raise or a diverged solve.

Issue 15.4: a GIMBAL_DEVICE_SET_ATTITUDE about 80° or more off the thrust axis raised (yaw 180°: InputError,
near-lateral: ZeroDivisionError) or diverged (pitch 45°/yaw 89° solved to -51931°). A direction beyond the
cone is turned back onto it on its own azimuth; the workspace clamp then takes it to the reachable boundary.
"""

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tvc.errors import InputError
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.kinematics import DIRECTION_CONE_RAD, NO_AZIMUTH, Kinematics, limit_violations

DEG = math.pi / 180
polar = st.floats(0.0, math.pi)
azimuth = st.floats(-math.pi, math.pi)
size = st.floats(1e-100, 1e100)
cone = st.floats(0.0, DIRECTION_CONE_RAD)
MOUNTS = [(0.0, -90.0, 0.0), (-90.0, 0.0, 90.0), (0.0, 90.0, 180.0), (0.0, -80.0, 15.0)]


def _direction(theta, psi, r=1.0):
    return (r * math.sin(theta) * math.cos(psi), r * math.sin(theta) * math.sin(psi), r * math.cos(theta))


def _polar_azimuth(v):
    return math.atan2(math.hypot(v[0], v[1]), v[2]), math.atan2(v[1], v[0])


@settings(max_examples=600, deadline=None)
@given(theta=polar, psi=azimuth, r=size, cone_rad=cone)
@example(theta=math.pi, psi=0.0, r=1.0, cone_rad=DIRECTION_CONE_RAD)  # straight back
@example(theta=math.pi / 2, psi=0.3, r=1.0, cone_rad=DIRECTION_CONE_RAD)  # lateral
@example(theta=math.radians(89.99), psi=1.0, r=1.0, cone_rad=DIRECTION_CONE_RAD)  # near-lateral
@example(theta=math.pi - 1e-7, psi=2.0, r=1.0, cone_rad=0.2)  # nearly back, but with an azimuth
def test_tilt_toward_points_along_any_direction_or_turns_towards_it_on_its_azimuth(theta, psi, r, cone_rad):
    d = _direction(theta, psi, r)
    tilt = Kinematics.tilt_toward(d, cone_rad)
    lateral = math.hypot(d[0], d[1]) / r
    if tilt is None:  # refused only where no azimuth exists
        assert lateral < NO_AZIMUTH and d[2] < 0.0
        return
    a, b = tilt
    assert math.isfinite(a) and math.isfinite(b)
    n = Kinematics.normal(a, b)
    n_polar, n_azimuth = _polar_azimuth(n)
    d_polar, d_azimuth = _polar_azimuth(d)
    if d_polar <= cone_rad:
        assert n == pytest.approx(tuple(x / r for x in d), abs=1e-9)  # exactly along it
    else:
        assert n_polar == pytest.approx(cone_rad, abs=1e-9)  # turned back onto the cone ...
        if cone_rad > 1e-6:
            assert math.remainder(n_azimuth - d_azimuth, math.tau) == pytest.approx(0.0, abs=1e-6)  # ... on its azimuth


@pytest.mark.parametrize(
    "bad", [(0.0, 0.0, 0.0), (math.nan, 0.0, 1.0), (0.0, math.inf, 1.0), (0.0, 0.0, -1.0), (0.0, 0.0, -5e-300)]
)
def test_tilt_toward_refuses_what_has_no_direction(bad):
    assert Kinematics.tilt_toward(bad) is None


@settings(max_examples=300, deadline=None)
@given(theta=st.floats(0.0, DIRECTION_CONE_RAD), psi=azimuth)
def test_the_solve_converges_on_the_whole_cone(theta, psi):
    d = _direction(theta, psi)
    assert Kinematics.normal(*Kinematics.tilt_for_direction(d)) == pytest.approx(d, abs=1e-9)


@pytest.mark.parametrize("d", [(1.0, 0.0, 0.01), (0.0, 1.0, 0.0), _direction(math.radians(61.0), 0.4)])
def test_tilt_for_direction_refuses_beyond_its_cone_with_a_typed_error(d):
    with pytest.raises(InputError):
        Kinematics.tilt_for_direction(d)


@pytest.mark.parametrize("mount", MOUNTS)
@settings(max_examples=300, deadline=None)
@given(pitch=st.floats(-math.pi / 2, math.pi / 2), yaw=st.floats(-math.pi, math.pi))
@example(pitch=0.0, yaw=math.pi)  # the yaw 180°
@example(pitch=math.radians(45.0), yaw=math.radians(89.0))  # diverged to -51931°
@example(pitch=0.0, yaw=math.radians(89.9999))  # near-lateral: ZeroDivisionError
@example(pitch=math.pi / 2, yaw=0.0)
def test_any_device_attitude_clamps_into_the_reachable_set_along_its_direction(ws, kin, cfg, mount, pitch, yaw):
    m = GimbalMap(mount, ws.reach_rad() + math.radians(1.0))
    tilt = m.tilt_for(pitch, yaw)
    force = (math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch))
    asked = tuple(-sum(m.R[i][j] * force[i] for i in range(3)) for j in range(3))  # the thrust axis, base frame
    asked_polar, asked_azimuth = _polar_azimuth(asked)
    if tilt is None:
        assert math.hypot(asked[0], asked[1]) < NO_AZIMUTH and asked[2] < 0.0  # asked straight backwards
        return
    c = ws.clamp(*tilt)
    assert math.isfinite(c.alpha_rad) and math.isfinite(c.beta_rad)
    assert not limit_violations(kin, cfg.limits, kin.inverse(c.alpha_rad, c.beta_rad))
    got_polar, got_azimuth = _polar_azimuth(Kinematics.normal(c.alpha_rad, c.beta_rad))
    if asked_polar <= ws.reach_rad() * 0.5:
        assert (c.alpha_rad, c.beta_rad) == pytest.approx(tilt, abs=1e-12) and not c.clamped  # well inside: as asked
    if asked_polar > math.radians(2.0):
        # the thrust turns the way it was asked (the clamp scales in the tilt plane: within half a degree)
        assert abs(math.degrees(math.remainder(got_azimuth - asked_azimuth, math.tau))) < 0.5
        assert got_polar <= asked_polar + 1e-9


def test_rates_through_the_map_stay_finite_at_the_boundary(ws):
    m = GimbalMap((0.0, -90.0, 0.0), ws.reach_rad() + math.radians(1.0))
    edge = ws.max_tilt_exact(0.0)
    rates = m.rates_for(edge, 0.0, 0.0, 2 * math.pi)
    assert rates is not None and all(math.isfinite(r) for r in rates)
