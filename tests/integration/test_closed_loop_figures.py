"""Issue 16.7: the paper's Fig. 24/25 through the simulator (`tvc analyze`), without and with the load feedforward."""

import numpy as np
import pytest
from msgspec.structs import replace

from tvc.config import load_config
from tvc.mechanism.dynamics import Dynamics
from tvc.tools.closed_loop import PAPER_FLOW_MS, paper_runs

pytestmark = pytest.mark.parallel  # offline or virtual time: ./test runs it beside others


@pytest.fixture(scope="module")
def runs():
    return paper_runs(load_config())


def _report(pid, ff):
    for s in (pid.summary, ff.summary):
        print(
            f"[report] Fig. 24/25 {'feedforward' if s.feedforward else 'PID only  '}: legs max {s.length_error_max_mm:.3f} mm "
            f"RMS {s.length_error_rms_mm:.3f} mm, tilt RMS {s.tilt_error_rms_deg:.3f}°, past the reach "
            f"{s.reach_overshoot_deg:.3f}°, forces vs inverse dynamics RMS {s.force_vs_model_rms_n:.2f} N"
        )


def test_the_length_response_follows_the_reachable_targets(runs):
    pid, ff = runs
    _report(pid, ff)
    assert pid.run.t_s[-1] == pytest.approx(4 * np.pi, abs=0.01)
    assert pid.summary.length_error_max_mm < 1.5 and pid.summary.length_error_rms_mm < 0.35
    assert ff.summary.length_error_max_mm < 0.8 and ff.summary.length_error_rms_mm < 0.3
    assert ff.summary.length_error_max_mm < 0.7 * pid.summary.length_error_max_mm
    assert ff.summary.tilt_error_rms_deg < pid.summary.tilt_error_rms_deg


def test_the_feedforward_run_overshoots_the_reach_less(runs):
    """α = -20° is out of reach (-14.7°): the legs drive into the edge; the PID alone passes it by 0.25°."""
    pid, ff = runs
    assert np.degrees(pid.run.reachable_rad[:, 0].min()) == pytest.approx(-14.73, abs=0.05)
    assert pid.summary.reach_overshoot_deg > 0.15
    assert ff.summary.reach_overshoot_deg < 0.05


def test_the_forces_agree_with_the_inverse_dynamics(runs):
    cfg = load_config()
    dyn = Dynamics(replace(cfg, environment=replace(cfg.environment, flow_speed_ms=PAPER_FLOW_MS)))
    for r in runs:
        run = r.run
        # held at the reach's edge (the setpoint beyond it), from 0.8 s after arriving to 50 ms before leaving, found
        # in the run (the reach depends on the stroke margin), not at fixed times
        edge = np.flatnonzero(run.setpoint_rad[:, 0] < run.reachable_rad[:, 0] - 1e-6)
        first = edge[: int(np.argmax(np.diff(edge) > 1)) + 1] if np.any(np.diff(edge) > 1) else edge  # the first visit
        plateau = (run.t_s > run.t_s[first[0]] + 0.8) & (run.t_s < run.t_s[first[-1]] - 0.05)
        assert plateau.sum() > 50
        statics = np.array([dyn.statics(q) for q in run.q[plateau]])
        steady = float(np.abs(run.forces_n[plateau] - statics).max())
        moving = (run.t_s > 0.5) & (run.t_s < 3.5)  # inside the reach, the asked trajectory itself
        nominal = float(np.sqrt(np.mean((run.forces_n[moving] - r.nominal_n[moving]) ** 2)))
        print(
            f"[report] Fig. 25 {'feedforward' if r.summary.feedforward else 'PID only'}: at the edge within {steady:.2f} N "
            f"of statics; moving, {nominal:.2f} N RMS from today's inverse-dynamics curve"
        )
        assert steady < 2.0
        assert nominal < 4.0
        print(f"[report]   0.5 s and more from the edge: {r.summary.force_vs_nominal_rms_n:.2f} N RMS from it")
        assert r.summary.force_vs_nominal_rms_n < 4.0
        assert r.summary.force_vs_model_rms_n < (2.5 if not r.summary.feedforward else 5.0)
