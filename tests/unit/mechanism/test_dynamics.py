import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvc.config import load_config
from tvc.mechanism.dynamics import Dynamics, Loads, actuator_buoyancy

tilt = st.floats(min_value=-math.radians(18), max_value=math.radians(18), allow_nan=False)


@pytest.fixture(scope="module")
def dyn(cfg):
    return Dynamics(cfg)


def q_of(a_deg, b_deg, h_m=0.33):
    return np.array([math.radians(a_deg), math.radians(b_deg), h_m])


@pytest.mark.parametrize(
    "angles,forces",
    [
        ((0, 0), (98.4099336402, 98.4099336402, 98.4099336402)),
        ((20, 0), (115.1801746683, 84.1157672989, 84.1157672989)),
    ],
)
def test_statics_reproduce_reference_forces(dyn, angles, forces):
    assert dyn.statics(q_of(*angles)) == pytest.approx(forces, abs=1e-6)


def test_hand_check_at_home(dyn):
    expected = (100 - 30 + 200 + 3 * (20 - 4.7) / 2) / (3 * 320 / math.sqrt(104000))
    assert dyn.statics(q_of(0, 0))[0] == pytest.approx(expected, abs=1e-8)


@settings(max_examples=60, deadline=None)
@given(tilt, tilt, st.sampled_from([0.0, 1.5, 2.5]), st.sampled_from([(0, 0, -1), (0, -1, 0), (1, 0, 0)]))
def test_virtual_work_agrees_with_newton_euler(a, b, speed, gravity):
    cfg = load_config(overrides={"environment": {"gravity_direction": list(gravity), "flow_speed_ms": speed}})
    dyn = Dynamics(cfg)
    q = np.array([a, b, 0.33])
    vw = dyn.statics(q)
    ne = dyn.equilibrium(q)
    assert vw == pytest.approx(ne.forces_n, abs=1e-5, rel=1e-7)


def test_legs_are_not_two_force_members(dyn):
    eq = dyn.equilibrium(q_of(20, 0))
    assert np.max(np.abs(eq.constraint_n)) > 10.0  # tens of N perpendicular to the legs' planes
    assert np.max(np.abs(dyn.equilibrium(q_of(0, 0)).constraint_n)) < 1e-9


def test_inverse_and_forward_dynamics_are_consistent(dyn):
    q = q_of(8, -5)
    qd = np.array([0.5, -0.3, 0.01])
    qdd = np.array([2.0, 1.0, -0.1])
    F = dyn.actuator_forces(q, qd, qdd, flow_speed_ms=2.5)
    assert dyn.accelerations(q, qd, F, flow_speed_ms=2.5) == pytest.approx(qdd, abs=1e-6)


def test_mass_matrix_is_symmetric_positive_definite(dyn):
    M = dyn.mass_matrix(q_of(10, 10))
    assert pytest.approx(M.T, abs=1e-6) == M
    assert np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) > 0)


def test_velocity_terms_match_energy_rate(dyn):
    """Along a free motion q̈ = M⁻¹(-c), the kinetic energy stays constant: q̇ᵀ(M q̈ + ½ Ṁ q̇) = 0."""
    q = q_of(5, 3)
    qd = np.array([0.8, -0.4, 0.02])
    c = dyn.velocity_terms(q, qd)
    eps = 1e-6
    Mdot = (dyn.mass_matrix(q + eps * qd) - dyn.mass_matrix(q - eps * qd)) / (2 * eps)
    # for any mechanical system, q̇ᵀ c = ½ q̇ᵀ Ṁ q̇
    assert qd @ c == pytest.approx(0.5 * qd @ Mdot @ qd, rel=1e-3, abs=1e-6)


def test_terms_in_one_pass_agree_with_the_separate_functions(dyn):
    q, qd = q_of(12, -7), np.array([0.5, 0.3, 0.01])
    M, Q, c, J = dyn.terms(q, qd)
    assert pytest.approx(dyn.mass_matrix(q), rel=1e-12) == M
    assert pytest.approx(dyn.generalized_loads(q), rel=1e-12) == Q
    assert c == pytest.approx(dyn.velocity_terms(q, qd), rel=1e-12)
    assert pytest.approx(dyn.leg_jacobian(q), rel=1e-9, abs=1e-12) == J


def test_duct_loads_vanish_without_flow_and_oppose_the_tilt(dyn):
    st0 = dyn.state(q_of(10, 0))
    assert np.allclose(dyn.duct_loads(st0, 0.0).force_n, 0.0)
    d = dyn.duct_loads(st0, 2.5)
    assert d.aoa_deg == pytest.approx(10.0, abs=1e-9)
    n = st0.normal
    lateral = n - (n @ dyn.flow_dir) * dyn.flow_dir
    assert d.force_n @ lateral < 0  # lift opposes the side the aft end turned to
    assert d.force_n @ dyn.flow_dir == pytest.approx(d.drag_n, abs=1e-9)
    qa = 0.5 * 1025 * 2.5**2 * 0.024
    assert d.lift_n == pytest.approx(qa * 0.47, rel=1e-9)


def test_duct_changes_the_forces_at_speed(dyn):
    still = dyn.statics(q_of(15, 0), flow_speed_ms=0.0)
    moving = dyn.statics(q_of(15, 0), flow_speed_ms=2.5)
    assert np.max(np.abs(moving - still)) > 5.0


def test_displacement_buoyancy_is_computed_from_the_sections():
    cfg = load_config(overrides={"actuator": {"buoyancy_mode": "displacement"}})
    fb, frac = actuator_buoyancy(cfg, 0.32249)
    volume = math.pi / 4 * (0.05**2 * 0.25 + 0.01**2 * (0.32249 - 0.25))
    assert fb == pytest.approx(1025 * 9.81 * volume, rel=1e-12)
    assert 0.3 < frac < 0.5
    longer, _ = actuator_buoyancy(cfg, 0.345)
    assert longer > fb  # more rod in the water


def test_thrust_sign_and_gravity_direction_are_parameters():
    base = Dynamics(load_config()).statics(q_of(0, 0))
    pull = Dynamics(load_config(overrides={"platform": {"thrust_sign": 1}})).statics(q_of(0, 0))
    assert pull == pytest.approx(base - 2 * 200 / (3 * 320 / math.sqrt(104000)), abs=1e-6)
    horizontal = Dynamics(load_config(overrides={"environment": {"gravity_direction": [0, -1, 0]}})).statics(q_of(0, 0))
    assert horizontal[1] == pytest.approx(horizontal[2], abs=1e-9)
    assert abs(horizontal[0] - horizontal[1]) > 1.0


def test_no_loads_means_no_static_forces(dyn):
    none = Loads(thrust=False, weight=False, buoyancy=False, duct=False)
    assert dyn.statics(q_of(12, -7), none) == pytest.approx([0, 0, 0], abs=1e-9)
