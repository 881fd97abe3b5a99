import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvc.config import load_config
from tvc.errors import InputError
from tvc.mechanism.kinematics import Kinematics, limit_margin, limit_violations
from tvc.mechanism.workspace import Workspace

angle = st.floats(min_value=-math.radians(40), max_value=math.radians(40), allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(angle, angle)
def test_clamp_never_leaves_the_reachable_set_and_keeps_direction(ws, kin, cfg, a, b):
    c = ws.clamp(a, b)
    assert not limit_violations(kin, cfg.limits, kin.inverse(c.alpha_rad, c.beta_rad))
    rho = math.hypot(a, b)
    if rho > 1e-9:
        # same direction: the cross product vanishes and the scale is in [0, 1]
        assert a * c.beta_rad - b * c.alpha_rad == pytest.approx(0.0, abs=1e-12)
        assert 0.0 <= c.scale <= 1.0
        assert c.alpha_rad * a + c.beta_rad * b >= 0.0


@settings(max_examples=200, deadline=None)
@given(angle, angle)
def test_clamp_keeps_reachable_tilts_and_moves_only_the_others(ws, a, b):
    c = ws.clamp(a, b)
    if ws.feasible(a, b):
        assert (c.alpha_rad, c.beta_rad, c.clamped) == (a, b, False)
    else:
        assert c.clamped
        # the clamped tilt sits on the boundary, to the table's resolution: 0.05° further along the ray is outside
        rho = math.hypot(c.alpha_rad, c.beta_rad)
        further = rho + math.radians(0.05)
        assert not ws.feasible(further * a / math.hypot(a, b), further * b / math.hypot(a, b))


def test_reachable_set_is_not_a_circle_and_names_what_binds(ws, cfg):
    rho = [r for _, r in ws.boundary()]
    assert math.degrees(min(rho)) < cfg.limits.tilt_max_deg - 1.0
    assert math.degrees(max(rho)) >= cfg.limits.tilt_max_deg
    kinds = {v.split()[2] if v.startswith("leg") else v.split()[0] for p, _ in ws.boundary()[::10] for v in ws.binding_limits(p)}
    assert "length" in kinds and "tilt" in kinds


@pytest.mark.parametrize("limits,binds", [({"spherical_max_deg": 20.0}, "spherical"), ({"revolute_min_deg": 82.5}, "revolute")])
def test_a_joint_limit_can_be_what_binds_and_the_clamp_respects_it(limits, binds):
    cfg = load_config(overrides={"limits": limits})
    kin = Kinematics(cfg.geometry)
    ws = Workspace(kin, cfg.limits)
    bound_by = {v for p, _ in ws.boundary()[::30] for v in ws.binding_limits(p)}
    assert any(binds in v for v in bound_by), bound_by
    for k in range(0, 360, 15):
        phi = math.radians(k)
        c = ws.clamp(math.radians(25) * math.cos(phi), math.radians(25) * math.sin(phi))
        assert c.clamped and not limit_violations(kin, cfg.limits, kin.inverse(c.alpha_rad, c.beta_rad))


def test_interpolated_boundary_is_close_to_exact(ws):
    for k in range(0, 3600, 37):
        phi = math.radians(k / 10)
        assert ws.max_tilt(phi) == pytest.approx(ws.max_tilt_exact(phi), abs=math.radians(0.05))


@settings(max_examples=400, deadline=None)
@given(angle, angle)
def test_limit_margin_is_nonnegative_exactly_when_nothing_is_violated(kin, cfg, a, b):
    pose = kin.inverse(a, b)
    assert (limit_margin(kin, cfg.limits, pose) >= 0.0) == (not limit_violations(kin, cfg.limits, pose))


def test_clamp_finds_the_boundary_in_a_few_evaluations(ws):
    """On the paper's 20° circle (outside the set in half the directions) a clamp needs a handful of margin
    evaluations (bisection needed about 35)."""
    calls = []
    margin = ws._margin
    ws._margin = lambda a, b: calls.append(1) or margin(a, b)
    phis = [math.radians(k + 0.3) for k in range(360)]
    try:
        out = [ws.clamp(math.radians(20) * math.cos(p), math.radians(20) * math.sin(p)) for p in phis]
    finally:
        del ws._margin
    assert len(calls) / len(phis) < 5.0
    assert sum(c.clamped for c in out) > 150
    for p, c in zip(phis, out):
        if c.clamped:  # on the boundary: never beyond it, and inside by no more than the table's error
            assert (
                ws.max_tilt_exact(p) - math.radians(0.05) <= math.hypot(c.alpha_rad, c.beta_rad) <= ws.max_tilt_exact(p) + 1e-10
            )


def test_origin_is_inside(ws):
    c = ws.clamp(0.0, 0.0)
    assert (c.alpha_rad, c.beta_rad, c.clamped) == (0.0, 0.0, False)


def test_a_repeated_clamp_is_answered_from_the_last_four_and_equals_a_fresh_one(ws):
    """A tick clamps the same setpoint until the autopilot sends a new one: no second root search."""
    points = [(math.radians(20) * math.cos(p), math.radians(20) * math.sin(p)) for p in (0.3, 1.0, 2.2, 4.0, 5.5)]
    first = [ws.clamp(a, b) for a, b in points]
    calls = []
    margin = ws._margin
    ws._margin = lambda a, b: calls.append(1) or margin(a, b)
    try:
        again = [ws.clamp(a, b) for a, b in points[1:]]  # the last four: no margin evaluated
        assert calls == [] and again == first[1:]
        assert ws.clamp(*points[0]) == first[0] and calls  # the fifth was forgotten: computed again
        assert len(ws._recent) == 4
    finally:
        del ws._margin


@pytest.mark.parametrize("limits", [{}, {"spherical_max_deg": 20.0}, {"revolute_min_deg": 82.5}, {"tilt_max_deg": 12.0}])
def test_a_tilt_inside_its_sectors_inner_radius_is_reachable_and_skips_the_limits(limits):
    """The shortcut of ``clamp``: every tilt within its sector's inner radius is reachable (checked on 20,000
    random tilts just inside it, for the default limits and three that bind elsewhere), the radius is within
    3 % of the boundary, and a clamp there evaluates no limit."""
    cfg = load_config(overrides={"limits": limits})
    kin = Kinematics(cfg.geometry)
    ws = Workspace(kin, cfg.limits)
    rnd = random.Random(7)
    for _ in range(20000):
        phi = rnd.uniform(-math.pi, math.pi)
        r = ws.inner_tilt(phi) * rnd.uniform(0.97, 1.0)
        assert ws.feasible(r * math.cos(phi), r * math.sin(phi)), (phi, r)
    for k in range(0, 3600, 7):
        phi = math.radians(k / 10)
        assert ws.max_tilt_exact(phi) * 0.97 <= ws.inner_tilt(phi) <= ws.max_tilt_exact(phi)
    calls = []
    margin = ws._margin
    ws._margin = lambda a, b: calls.append(1) or margin(a, b)
    try:
        c = ws.clamp(0.9 * ws.inner_tilt(1.0) * math.cos(1.0), 0.9 * ws.inner_tilt(1.0) * math.sin(1.0))
        assert not c.clamped and calls == []
        ws.clamp(1.001 * ws.inner_tilt(1.0) * math.cos(1.0), 1.001 * ws.inner_tilt(1.0) * math.sin(1.0))
        assert calls  # beyond it: the limits are evaluated
    finally:
        del ws._margin


@settings(max_examples=400, deadline=None)
@given(angle, angle)
def test_the_workspaces_margin_is_limit_margin_of_the_pose_bit_for_bit(ws, kin, cfg, a, b):
    """``Workspace.margin`` computes ``limit_margin`` without building the pose: the same float, not a close one."""
    assert ws.margin(a, b) == limit_margin(kin, cfg.limits, kin.inverse(a, b, ws.h_mm))


def test_the_workspaces_margin_refuses_a_non_finite_tilt(ws):
    with pytest.raises(InputError, match="finite"):
        ws.margin(math.nan, 0.0)
