"""`tvc review` finds the tilt steps of a real recording (`tvc run --with-sim --script demo`, real time) and
reports their step-response figures in its text, its JSON and a plot."""

import itertools
import json
import subprocess
import sys

import pytest

from tests.support.loop_health import Window, starved

# the demo script's steps that are held ≥ 0.8 s (tvc.control.setpoint.demo_script), by their final value:
# from the circle's end (0°, 20°) to β +10°, to α -12°, to (8°, -8°), and after the link loss (the driver at
# neutral) to (6°, 6°)
DEMO_STEPS_DEG = [(0.0, 10.0), (-12.0, 0.0), (8.0, -8.0), (6.0, 6.0)]
TVC = [sys.executable, "-m", "tvc"]
DURATION_S = 29.5  # to 2 s after the last of them (the script: 31.6 s)


def test_review_finds_the_demo_s_steps_and_their_overshoot(tmp_path):
    rec = tmp_path / "rec"
    # the conditions of the docs' figures: the feedforward and the load monitor off (the defaults when they were
    # measured), said here so that a change of default does not change what this test measures
    config = tmp_path / "tvc.toml"
    config.write_text("[control]\nload_feedforward = false\nload_monitor = false\n")
    args = ["run", "--config", str(config), "--with-sim", "--script", "demo", "--no-mavlink", "--json"]
    args += ["--record-dir", str(rec), "--duration-s", str(DURATION_S)]
    run = subprocess.run([*TVC, *args], capture_output=True, text=True, cwd=tmp_path, timeout=DURATION_S + 30)
    assert run.returncode == 0, run.stderr[-2000:]
    loop = json.loads(run.stdout.splitlines()[-1])
    print(f"[report] tvc run: {loop['ticks']} ticks, {loop['late_ticks']} late, longest {loop['max_tick_work_us']:.0f} µs")
    files = sorted(rec.glob("*.mcap"))
    png = tmp_path / "review.png"
    r = subprocess.run(
        [sys.executable, "-m", "tvc", "review", *map(str, files), "--json", "--plot", str(png)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    sr = summary["step_response"]
    assert sr["setpoint_source"] == "/tvc/setpoints"
    assert sr["state_period_s"] == pytest.approx(0.05, rel=0.05)
    steps = sr["steps"]
    for s in steps:
        settle = {x["band_deg"]: (x["from_setpoint_s"], x["from_limited_s"]) for x in s["settling"]}
        print(
            f"[report] step at {s['t_s']:.2f} s, {s['size_deg']:.1f}° to ({s['final_deg'][0]:.1f}, {s['final_deg'][1]:.1f}): "
            f"overshoot {s['overshoot_deg']:.2f}° ({s['overshoot_pct']:.1f} %), rise {s['rise_s']}, limited arrives "
            f"{s['limited_arrival_s']:.2f} s; settled within 0.5° {settle[0.5]} s, within 0.2° {settle[0.2]} s "
            f"(from the setpoint, from the limited); error from 0.25 s after {s['error_after_deg']}"
        )
    finals = [tuple(s["final_deg"]) for s in steps]
    assert [f == pytest.approx(d, abs=0.2) for f, d in zip(finals, DEMO_STEPS_DEG, strict=True)] == [True] * 4, finals
    gaps = [b["t_s"] - a["t_s"] for a, b in itertools.pairwise(steps)]
    assert gaps == pytest.approx([3.0, 3.0, 6.0], abs=0.1)  # the script's 3 s steps and the 3 s link loss
    # docs/model-in-the-loop.md: steps from rest overshoot by 0.94-1.66° with the feedforward off (virtual time,
    # 200 Hz; a 20 Hz recording samples the peak up to 25 ms off it). The first step starts from the circle's
    # motion (the limited setpoint at (-0.9°, 17.5°), moving), a smaller step with less to overshoot.
    # On a starved host (tests/support/loop_health.py) the stalls add their own overshoot (docs/model-in-the-loop.md
    # "Stalls"): the run's figures are then only bounded, and what review found is still judged below.
    window = Window.of_run(loop)
    if window.on_time:
        assert 0.4 <= steps[0]["overshoot_deg"] <= 1.7, steps[0]
        for s in steps[1:]:
            assert 0.9 <= s["overshoot_deg"] <= 1.7, s
    else:
        starved("the overshoot within 0.9-1.7° (judged within 0.2-4°), settled within 2 s (judged: 4 s)", window)
        assert [0.2 <= s["overshoot_deg"] <= 4.0 for s in steps] == [True] * 4, steps
    for s in steps:
        assert s["overshoot_pct"] == pytest.approx(100 * s["overshoot_deg"] / s["size_deg"])
        assert 0.1 < s["rise_s"] < s["limited_arrival_s"] + 0.2
        s05, s02 = s["settling"]
        assert s05["from_setpoint_s"] is not None and s02["from_setpoint_s"] is not None
        assert s05["from_setpoint_s"] <= s02["from_setpoint_s"] < (2.0 if window.on_time else 4.0)
        assert s02["from_setpoint_s"] - s02["from_limited_s"] == pytest.approx(s["limited_arrival_s"])
    text = subprocess.run(
        [sys.executable, "-m", "tvc", "review", *map(str, files)], capture_output=True, text=True, timeout=60
    ).stdout
    assert "step responses: 4 " in text and text.count("overshoot ") == 4
    assert summary["plot_steps"] == str(tmp_path / "review-steps.png")
    assert (tmp_path / "review-steps.png").stat().st_size > 30_000


def test_review_plots_and_summarizes_the_recorded_loads(tmp_path):
    """The load monitor on: /tvc/loads recorded, summarized and drawn into OUT-loads.png."""
    rec = tmp_path / "rec"
    config = tmp_path / "tvc.toml"
    config.write_text("[control]\nload_monitor = true\n")
    args = ["run", "--config", str(config), "--with-sim", "--script", "circle", "--no-mavlink", "--record-dir", str(rec)]
    args += ["--duration-s", "6"]
    run = subprocess.run([*TVC, *args], capture_output=True, text=True, cwd=tmp_path, timeout=40)
    assert run.returncode == 0, run.stderr[-2000:]
    png = tmp_path / "review.png"
    r = subprocess.run(
        [*TVC, "review", *map(str, sorted(rec.glob("*.mcap"))), "--json", "--plot", str(png)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    loads = summary["loads"]
    print(f"[report] recorded loads: {loads}")
    # 50 Hz at most, when the loop has the time; a slow CI host's in-process service gave it 24-31 Hz (the rate in
    # wall time is a benchmark's: tests/bench/run.py --service); review reports what the recording holds
    assert loads["estimates"] >= 50 and 0.0 < loads["rate_hz"] <= 52.0
    assert loads["thrust_n"]["mean"] == pytest.approx(200.0, abs=10.0)  # platform.thrust_n, the simulator's too
    # the load faults that the recording's events raised, by kind (false alarms are for the detector's own tests)
    raised = {e["kind"] for e in summary["timeline"] if e["event"] == "fault"} & {"duct_fouling", "leg_friction"}
    assert loads["findings"] == sorted(raised)
    assert summary["plot_loads"] == str(tmp_path / "review-loads.png")
    assert (tmp_path / "review-loads.png").stat().st_size > 50_000
