"""tvc.tools.step_response: the tilt steps found in series and their figures, on synthetic series whose
figures are known exactly (piecewise-linear responses, which the interpolation reproduces), and on the
driver against the simulator in virtual time (the figures of tests/support/response.py)."""

import math
from pathlib import Path

import numpy as np
import pytest

from tests.support.response import step_response
from tests.support.rig import Rig
from tvc.io.recorder import Recording
from tvc.tools.review import _loads_series, plots, render_text, step_series, summarize
from tvc.tools.step_response import StepRule, TiltSeries, find_steps

DT_S = 0.01  # the state series' period
RAW_DT_S = 0.02  # the setpoints' (a 50 Hz stream)
NAN = math.nan


def series(t, alpha, beta):
    return TiltSeries(tuple(float(x) for x in t), tuple(float(x) for x in alpha), tuple(float(x) for x in beta))


def times(end_s, dt_s):
    """k·dt as k / (1/dt): 1.25 and 1.5 stay exact, so the boundaries below are sample instants."""
    return np.arange(round(end_s / dt_s) + 1) / round(1 / dt_s)


def piecewise(t, points):
    """Linear between the (time, value) points, constant outside."""
    return np.interp(t, [p[0] for p in points], [p[1] for p in points])


# One 10° step at t = 1 s, held until 3 s. The limited setpoint ramps 0 → 10° from 1.0 to 1.25 s; the
# estimate rises to 11.5° at 1.5 s (23°/s), falls to 10.3° at 1.8 s, to 10.1° at 2.0 s, and stays there.
# Known: overshoot 1.5° (15 %); 10 % at 1 + 1/23 s, 90 % at 1 + 9/23 s: rise 8/23 s; the limited setpoint
# arrives at 1.25 s; within 0.5° from 1.75 s, within 0.2° from 1.9 s; the largest error from 1.5 s is 1.5°.
LIMITED = [(1.0, 0.0), (1.25, 10.0)]
ESTIMATE = [(1.0, 0.0), (1.5, 11.5), (1.8, 10.3), (2.0, 10.1)]
RAW = [(0.0, 0.0), (1.0 - 1e-9, 0.0), (1.0, 10.0), (3.0 - 1e-9, 10.0), (3.0, 0.0)]


def one_step(direction=(1.0, 0.0), origin=(0.0, 0.0), cross_deg=0.0, end_s=4.0):
    """The step above, along ``direction`` from ``origin``; ``cross_deg``: an error across it from the jump on."""
    u = np.asarray(direction) / np.hypot(*direction)
    n = np.array([-u[1], u[0]])
    st, rt = times(end_s, DT_S), times(end_s, RAW_DT_S)
    rs = piecewise(rt, RAW)
    lim = np.asarray(origin) + np.outer(piecewise(st, LIMITED) * (st <= 3.0), u)  # back to 0 the tick after
    along = piecewise(st, ESTIMATE) * (st <= 3.0)
    est = np.asarray(origin) + np.outer(along, u) + np.outer(cross_deg * (st > 1.0), n)
    raw = np.asarray(origin) + np.outer(rs, u)
    return series(rt, *raw.T), series(st, *lim.T), series(st, *est.T)


def test_a_step_s_figures_are_the_known_ones():
    (step,) = [s for s in find_steps(*one_step()) if s.t_s < 2.0]
    print(f"[report] synthetic 10° step: {step.overshoot_deg:.4f}° overshoot, rise {step.rise_s:.5f} s, {step.settling}")
    assert step.t_s == pytest.approx(1.0, abs=1e-12)
    assert step.size_deg == pytest.approx(10.0, abs=1e-9)
    assert step.final_deg == pytest.approx((10.0, 0.0), abs=1e-9) and step.start_deg == pytest.approx((0.0, 0.0), abs=1e-9)
    assert step.setpoint_deg == pytest.approx((10.0, 0.0), abs=1e-9)
    assert step.hold_s == pytest.approx(2.0, abs=1e-9)
    assert step.overshoot_deg == pytest.approx(1.5, abs=1e-9)
    assert step.overshoot_pct == pytest.approx(15.0, abs=1e-7)
    assert step.rise_s == pytest.approx(8 / 23, abs=1e-9)
    assert step.limited_arrival_s == pytest.approx(0.25, abs=1e-9)
    s05, s02 = step.settling
    assert (s05.band_deg, s02.band_deg) == (0.5, 0.2)
    assert s05.from_setpoint_s == pytest.approx(0.75, abs=1e-9) and s05.from_limited_s == pytest.approx(0.5, abs=1e-9)
    assert s02.from_setpoint_s == pytest.approx(0.9, abs=1e-9) and s02.from_limited_s == pytest.approx(0.65, abs=1e-9)
    assert step.error_after_deg == pytest.approx(1.5, abs=1e-9)
    tr = step.trace
    assert tr.t_s[0] == pytest.approx(0.0, abs=1e-12) and tr.t_s[-1] == pytest.approx(1.99, abs=1e-9)
    assert max(tr.along_deg) == pytest.approx(1.5, abs=1e-9) and tr.along_deg[0] == pytest.approx(-10.0, abs=1e-9)


def test_the_return_is_a_step_too_measured_back_along_its_own_direction():
    _, back = find_steps(*one_step(end_s=4.5))
    assert back.t_s == pytest.approx(3.0, abs=1e-12)
    assert back.start_deg == pytest.approx((10.0, 0.0), abs=1e-9) and back.final_deg == pytest.approx((0.0, 0.0), abs=1e-9)
    assert back.overshoot_deg == pytest.approx(0.0, abs=1e-12)  # both fall to 0 at once, no overshoot
    assert back.hold_s == pytest.approx(1.5, abs=1e-9)  # to the end of the recording


@pytest.mark.parametrize(
    ("direction", "origin"), [((-0.6, 0.8), (2.0, -1.0)), ((0.0, -1.0), (0.0, 5.0)), ((1.0, 1.0), (-4.0, -4.0))]
)
def test_figures_do_not_depend_on_the_step_s_direction_or_start(direction, origin):
    step = find_steps(*one_step(direction, origin))[0]
    assert step.size_deg == pytest.approx(10.0, abs=1e-9)
    assert step.overshoot_deg == pytest.approx(1.5, abs=1e-9) and step.rise_s == pytest.approx(8 / 23, abs=1e-9)
    assert [s.from_limited_s for s in step.settling] == pytest.approx([0.5, 0.65], abs=1e-9)


def test_an_error_across_the_step_counts_in_the_settling_not_in_the_overshoot():
    step = find_steps(*one_step(cross_deg=0.3))[0]
    assert step.overshoot_deg == pytest.approx(1.5, abs=1e-9)
    s05, s02 = step.settling
    # within 0.5° when the along error is 0.4° (√(0.4² + 0.3²) = 0.5): est = 10.4 at 1.775 s (the norm is not
    # linear between the samples: 45 µs off)
    assert s05.from_setpoint_s == pytest.approx(0.775, abs=1e-4)
    assert s02.from_setpoint_s is None and s02.from_limited_s is None  # 0.3° across never settles within 0.2°


def test_small_jumps_short_holds_and_a_smooth_stream_are_not_steps():
    raw, lim, est = one_step()
    for scale, expected in ((0.15, 0), (0.25, 1)):  # 1.5° and 2.5° steps, everything scaled
        scaled = [series(s.t_s, np.asarray(s.alpha_deg) * scale, s.beta_deg) for s in (raw, lim, est)]
        assert len([s for s in find_steps(*scaled) if s.t_s == 1.0]) == expected, scale
    for hold_s, expected in ((0.7, 0), (0.9, 1)):
        rt = np.asarray(raw.t_s)
        back = np.where((rt >= 1.0) & (rt < 1.0 + hold_s), 10.0, 0.0)
        found = find_steps(series(rt, back, raw.beta_deg), lim, est, StepRule(hold_min_s=0.8))
        assert len([s for s in found if s.t_s == 1.0]) == expected, hold_s
    st, rt = times(10.0, DT_S), times(10.0, RAW_DT_S)
    circle = series(rt, 20 * np.sin(rt), 20 * np.cos(rt))
    follows = series(st, 20 * np.sin(st), 20 * np.cos(st))
    assert find_steps(circle, follows, follows) == []


def test_a_step_after_the_setpoint_was_lost_starts_where_the_limited_setpoint_was():
    """The link comes back with (6°, 6°) after a loss during which the driver went to neutral."""
    st, rt = times(4.0, DT_S), times(4.0, RAW_DT_S)
    raw_a = np.where(rt < 0.5, 8.0, np.where(rt < 2.0, NAN, 6.0))
    raw_b = np.where(rt < 0.5, -8.0, np.where(rt < 2.0, NAN, 6.0))
    ramp = np.clip((st - 2.0) / 0.2, 0.0, 1.0)
    neutral = np.clip(1.0 - (st - 1.0) / 0.3, 0.0, 1.0) * (st < 2.0)  # (8, -8) → (0, 0) from 1.0 s
    lim = series(st, 8.0 * neutral + 6.0 * ramp, -8.0 * neutral + 6.0 * ramp)
    (step,) = find_steps(series(rt, raw_a, raw_b), lim, lim)  # the jump (8, -8) → gap is not one
    assert step.t_s == pytest.approx(2.0, abs=1e-12)
    assert step.start_deg == pytest.approx((0.0, 0.0), abs=1e-9)
    assert step.size_deg == pytest.approx(6.0 * math.sqrt(2), abs=1e-9)
    assert step.limited_arrival_s == pytest.approx(0.2, abs=1e-9)
    assert step.overshoot_deg == pytest.approx(0.0, abs=1e-12)


def test_a_setpoint_beyond_the_reach_is_measured_to_where_it_was_clamped():
    raw, lim, est = one_step()
    far = series(raw.t_s, np.asarray(raw.alpha_deg) * 3.0, raw.beta_deg)  # 30°, clamped to 10°
    step = find_steps(far, lim, est)[0]
    assert step.setpoint_deg == pytest.approx((30.0, 0.0), abs=1e-9)
    assert step.size_deg == pytest.approx(10.0, abs=1e-9) and step.overshoot_deg == pytest.approx(1.5, abs=1e-9)


def test_a_response_that_does_not_settle_and_tracking_that_stops():
    raw, lim, est = one_step()
    t = np.asarray(est.t_s)
    ringing = np.asarray(est.alpha_deg) + np.where(t > 1.5, 0.4 * np.sin(2 * np.pi * 3 * t), 0.0)
    step = find_steps(raw, lim, series(t, ringing, est.beta_deg))[0]
    assert step.settling[0].from_setpoint_s is not None  # within 0.5° (0.1 + 0.4)
    assert step.settling[1].from_setpoint_s is None and step.settling[1].from_limited_s is None
    stopped = series(t, np.where(t > 1.6, NAN, lim.alpha_deg), lim.beta_deg)  # the driver left ACTIVE at 1.6 s
    assert [s for s in find_steps(raw, stopped, est) if s.t_s < 2.0] == []


def test_series_of_unequal_lengths_or_times_are_refused():
    raw, lim, est = one_step()
    with pytest.raises(ValueError, match="as many"):
        find_steps(series(raw.t_s, raw.alpha_deg, raw.beta_deg[:-1]), lim, est)
    with pytest.raises(ValueError, match="same times"):
        find_steps(raw, lim, series(np.asarray(est.t_s) + 0.001, est.alpha_deg, est.beta_deg))


def test_an_underdamped_second_order_step_has_its_analytic_overshoot_and_settling():
    zeta, wn = 0.4, 20.0  # overshoot exp(-πζ/√(1-ζ²)) = 25.4 %

    def y(tau):
        wd = wn * math.sqrt(1 - zeta**2)
        return 1 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tau))

    st = times(4.0, 0.001)
    setpoint = series(st, np.where(st >= 1.0, 8.0, 0.0), np.zeros_like(st))
    lim = series(st, np.where(st > 1.0, 8.0, 0.0), np.zeros_like(st))  # the tick after the jump
    step = find_steps(setpoint, lim, series(st, 8.0 * y(np.clip(st - 1.0, 0.0, None)), np.zeros_like(st)))[0]
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    fine = np.arange(1_000_001) * 1e-6  # the last time |8·y - 8| = 0.5 and 0.2, to 1 µs
    settled = [float(fine[np.nonzero(np.abs(8 * y(fine) - 8) > band)[0][-1]]) for band in (0.5, 0.2)]
    print(
        f"[report] second order ζ {zeta}: overshoot {step.overshoot_pct:.4f} % (analytic {expected:.4f} %), "
        f"settled {[s.from_setpoint_s for s in step.settling]} s ({settled})"
    )
    assert step.overshoot_pct == pytest.approx(expected, abs=0.01)  # the peak between 1 ms samples
    assert [s.from_setpoint_s for s in step.settling] == pytest.approx(settled, abs=1e-5)
    assert step.limited_arrival_s == pytest.approx(0.001, abs=1e-9)
    assert [s.from_limited_s for s in step.settling] == pytest.approx([x - 0.001 for x in settled], abs=1e-5)


def test_the_driver_s_steps_in_virtual_time_match_the_feedforward_tests_figures():
    """The figures of a recorded-like 200 Hz series of the rig (the load feedforward on, the default) are those of
    tests/support/response.py; decimated to the recordings' 20 Hz they stay within one period."""
    rig = Rig()
    rig.active()
    first = len(rig.outputs)
    figures = step_response(rig, 10.0, 0.0)
    outs = rig.outputs[first:]
    rest_ticks = round(0.4 * rig.cfg.control.rate_hz)
    t = np.arange(len(outs)) / rig.cfg.control.rate_hz
    # each setpoint arrives half a period before the tick that takes it
    commanded = [0.0 if k < rest_ticks else 10.0 for k in range(len(outs))]
    raw = series(t - 0.5 / rig.cfg.control.rate_hz, commanded, np.zeros(len(outs)))
    lim = series(t, [o.status.limited.alpha_deg for o in outs], [o.status.limited.beta_deg for o in outs])
    est = series(t, [o.status.estimate.alpha_deg for o in outs], [o.status.estimate.beta_deg for o in outs])
    (step,) = find_steps(raw, lim, est, StepRule(hold_min_s=0.8))
    print(
        f"[report] rig 10° step at 200 Hz: overshoot {step.overshoot_deg:.3f}° ({step.overshoot_pct:.1f} %), "
        f"rise {step.rise_s:.3f} s, limited arrives {step.limited_arrival_s:.3f} s, settled within 0.5°/0.2° "
        f"{step.settling[0].from_limited_s:.3f}/{step.settling[1].from_limited_s:.3f} s after it; "
        f"response.py: {figures}"
    )
    assert step.overshoot_deg == pytest.approx(figures.overshoot_deg, abs=1e-9)
    assert 0.0 < step.overshoot_deg <= 0.3  # issue 16.1's goal with the feedforward (without it: 0.94-1.66°)
    # response.py's arrival is the limited setpoint exactly at its final value: 10 ms after it is within 0.001°
    # (the limiter passes it by 0.00013° and comes back)
    (exact,) = find_steps(raw, lim, est, StepRule(arrive_tol_deg=1e-9))
    assert exact.limited_arrival_s == pytest.approx(step.limited_arrival_s + 0.010, abs=1e-9)
    # response.py counts to the sample after the last one outside, this interpolates: up to a period earlier
    # (with the feedforward the tilt can be within 0.2° before the limited setpoint arrives: response.py says 0)
    assert 0.0 <= figures.settling_time_s - max(0.0, exact.settling[1].from_limited_s) <= 1 / rig.cfg.control.rate_hz
    assert exact.error_after_deg == pytest.approx(figures.settle_error_deg, abs=1e-9)
    every = 10  # 20 Hz
    decimated = [series(s.t_s[::every], s.alpha_deg[::every], s.beta_deg[::every]) for s in (raw, lim, est)]
    (coarse,) = find_steps(*decimated)
    print(
        f"[report] the same at 20 Hz: overshoot {coarse.overshoot_deg:.3f}°, rise {coarse.rise_s:.3f} s, "
        f"limited arrives {coarse.limited_arrival_s:.3f} s, within 0.2° {coarse.settling[1].from_limited_s:.3f} s after it"
    )
    assert coarse.overshoot_deg == pytest.approx(step.overshoot_deg, abs=0.1)
    assert coarse.rise_s == pytest.approx(step.rise_s, abs=0.05)
    assert coarse.limited_arrival_s == pytest.approx(step.limited_arrival_s, abs=0.05 + 1e-9)
    assert coarse.settling[1].from_setpoint_s == pytest.approx(step.settling[1].from_setpoint_s, abs=0.05)


# ---------------------------------------------------------------------- from a recording (tvc.tools.review)
T0_NS = 1_765_000_000_000_000_000  # wall-clock log times, as recorded


def recording(raw, lim, est, setpoints_topic=True, loads=0):
    """The series as a recording's messages: /tvc/state at the state times, /tvc/setpoints at the raw ones."""

    def ns(t):
        return T0_NS + round(t * 1e9)

    states = []
    for t, la, lb, ea, eb in zip(lim.t_s, lim.alpha_deg, lim.beta_deg, est.alpha_deg, est.beta_deg, strict=True):
        sp = np.interp(t, raw.t_s, raw.alpha_deg), np.interp(t, raw.t_s, raw.beta_deg)
        states.append(
            (
                ns(t),
                {
                    "stamp_ns": round(t * 1e9),
                    "state": "active",
                    "setpoint_fresh": True,
                    "setpoint_timeout_s": 0.5,
                    "setpoint": {"mode": "angle", "alpha_deg": sp[0], "beta_deg": sp[1]},
                    "limited": {"alpha_deg": la, "beta_deg": lb},
                    "estimate": {"alpha_deg": ea, "beta_deg": eb},
                },
            )
        )
    messages = {"/tvc/state": states}
    if setpoints_topic:
        messages["/tvc/setpoints"] = [
            (ns(t), {"mode": "angle", "alpha_deg": a, "beta_deg": b}) for t, a, b in zip(raw.t_s, raw.alpha_deg, raw.beta_deg)
        ]
    if loads:
        messages["/tvc/loads"] = [
            (
                ns(t + 0.05),
                {
                    "stamp_ns": round((t + 0.05) * 1e9),
                    "estimate_ns": round(t * 1e9),
                    "thrust_n": 100.0 + t,
                    "thrust_sigma_n": 2.0,
                    "lateral_n": [1.0, -1.0],
                    "lateral_sigma_n": [0.5, 0.5],
                    "force_measured_n": [10.0, 20.0, 30.0],
                    "force_predicted_n": [11.0, 19.0, 30.0],
                    "duct_score": 1.0,
                    "leg_scores": [0.5, 2.0, 1.0],
                    "threshold": 13.8,
                },
            )
            for t in np.arange(loads) * 0.02
        ]
    return Recording([Path("synthetic.mcap")], messages=messages)


def test_the_review_reads_the_setpoints_with_their_gaps_or_else_the_state_s():
    rt = np.array([0.0, 0.02, 0.04, 1.5, 1.52])
    raw = series(rt, [1.0, 1.0, 1.0, 5.0, 5.0], [2.0, 2.0, 2.0, 0.0, 0.0])
    st = np.array([0.01, 0.03])
    lim = series(st, [0.0, 0.0], [0.0, 0.0])
    rec = recording(raw, lim, lim)
    rec.messages["/tvc/setpoints"][-1][1]["mode"] = "rate"  # a rate setpoint is no angle
    got, limited, _, source = step_series(rec)
    assert source == "/tvc/setpoints"
    assert got.t_s == pytest.approx([-0.01, 0.01, 0.03, 0.53, 1.49, 1.51])  # the gap: stale 0.5 s after the last
    assert got.alpha_deg[:3] == (1.0, 1.0, 1.0) and math.isnan(got.alpha_deg[3]) and got.alpha_deg[4] == 5.0
    assert math.isnan(got.alpha_deg[5])
    assert limited.t_s == pytest.approx([0.0, 0.02])  # seconds since the first state message
    rec = recording(raw, lim, lim, setpoints_topic=False)
    rec.messages["/tvc/state"][1][1]["setpoint_fresh"] = False
    got, _, _, source = step_series(rec)
    assert source == "/tvc/state" and got.alpha_deg[0] == 1.0 and math.isnan(got.alpha_deg[1])


def test_the_review_reports_a_recorded_step_in_text_json_and_plots(tmp_path):
    rec = recording(*one_step(), loads=200)
    summary = summarize(rec)
    sr = summary["step_response"]
    assert sr["setpoint_source"] == "/tvc/setpoints" and sr["state_period_s"] == pytest.approx(DT_S)
    first, back = sr["steps"]
    assert first["overshoot_deg"] == pytest.approx(1.5, abs=1e-6) and first["overshoot_pct"] == pytest.approx(15.0, abs=1e-5)
    assert first["rise_s"] == pytest.approx(8 / 23, abs=1e-6) and "trace" not in first
    assert [x["from_limited_s"] for x in first["settling"]] == pytest.approx([0.5, 0.65], abs=1e-6)
    assert back["final_deg"] == pytest.approx([0.0, 0.0], abs=1e-9)
    text = render_text(summary)
    assert "step responses: 2 (a setpoint jump > 2° held ≥ 0.8 s, from /tvc/setpoints; estimate sampled every 10 ms)" in text
    assert "10.0° to (10.0°, 0.0°): overshoot 1.50° (15.0 %), rise 0.35 s, limited setpoint arrives 0.25 s" in text
    assert "settled within 0.5° 0.75 s (0.50 s), 0.2° 0.90 s (0.65 s); error from 0.25 s after the arrival ≤ 1.50°" in text
    written = plots(rec, tmp_path / "r.png", (300.0, 340.0))
    assert written == {k: tmp_path / f"r{s}.png" for k, s in (("plot", ""), ("plot_steps", "-steps"), ("plot_loads", "-loads"))}
    assert all(p.stat().st_size > 20_000 for p in written.values())
    assert set(plots(recording(*one_step()), tmp_path / "q.png")) == {"plot", "plot_steps"}  # no /tvc/loads: no plot


def test_the_loads_series_places_each_estimate_at_its_window_s_centre():
    s = _loads_series(recording(*one_step(), loads=3))
    assert s["t"] == pytest.approx([0.0, 0.02, 0.04])  # published 50 ms later
    assert s["thrust"] == pytest.approx([100.0, 100.02, 100.04]) and s["lat_j"] == [-1.0] * 3
    assert s["pred1"] == [19.0] * 3 and s["leg_score1"] == [2.0] * 3 and s["threshold"] == [13.8] * 3


def test_the_review_summarizes_the_loads_and_names_the_load_findings():
    rec = recording(*one_step(), loads=101)
    assert "loads" not in summarize(recording(*one_step()))  # no /tvc/loads: no loads summary
    rec.messages["/tvc/events"] = [
        (T0_NS + 10**9, {"event": "fault", "kind": "duct_fouling", "action": "report"}),
        (T0_NS + 2 * 10**9, {"event": "fault", "kind": "silent", "leg": 1, "action": "hold"}),  # not a load fault
    ]
    loads = summarize(rec)["loads"]
    assert loads["estimates"] == 101 and loads["rate_hz"] == pytest.approx(50.0)
    assert loads["thrust_n"] == pytest.approx({"mean": 101.0, "min": 100.0, "max": 102.0})
    assert loads["lateral_n"] == pytest.approx({"rms": math.sqrt(2), "max": math.sqrt(2)})
    assert loads["score_max"] == {"duct": 1.0, "legs": [0.5, 2.0, 1.0]} and loads["threshold"] == 13.8
    assert loads["findings"] == ["duct_fouling"]
    text = render_text(summarize(rec))
    assert "loads (/tvc/loads): 101 estimates at 50.0 Hz; thrust mean 101.0 N (100..102 N); lateral load RMS 1.4 N" in text
    assert "largest test statistics: duct 1.0, legs 0.5/2.0/1.0 (alarm level 13.8); load findings: duct_fouling" in text
