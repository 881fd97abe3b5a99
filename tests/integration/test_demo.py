"""`tvc demo`, the README's main job: in one process here, as separate processes on vcan."""

import json
import statistics
import subprocess
import sys

import pytest

from tvc.io.recorder import read


def run_demo(tmp_path, seconds):
    r = subprocess.run(
        [sys.executable, "-m", "tvc", "demo", "--out", str(tmp_path), "--duration-s", str(seconds)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout, json.loads((tmp_path / "summary.json").read_text())


def starved_simulator_faults(timeline):
    """The faults that follow within 0.5 s a moment when all three actuators went silent together: the simulator's
    process was starved (separate hardware on a vehicle). Its firmware's watchdog then holds, and a leg held near
    a stroke end sags past it under the load (``out_of_stroke``: disabled until it reads inside again)."""
    starved = starved_moments(timeline)
    return [e for e in timeline if e["event"] == "fault" and any(0.0 <= e["t_s"] - t <= 0.5 for t in starved)]


def starved_moments(timeline):
    """The times at which all three actuators went silent together (the simulator's process starved)."""
    silent_s = [e["t_s"] for e in timeline if e["event"] == "fault" and e["kind"] == "silent"]
    return sorted({t for t in silent_s if sum(1 for u in silent_s if abs(u - t) < 0.1) >= 3})


def check(out, summary, tmp_path, rms_bound_deg, straight_to_active=True, monitor_judged=True, starved_ok=False):
    assert "tvc demo:" in out and "link loss" in out and "paper circle" in out  # progress is shown
    assert all(summary["closed"].values()) and summary["topics"]["/tvc/state"]["messages"] > 100
    assert summary["tracking_error_deg"]["alpha_deg"]["rms"] < rms_bound_deg  # steps and a sped-up circle included
    # the link loss in the autopilot's STATUSTEXTs, in order; a load finding's text may come between them (a CI
    # guest's starved loop once gave a false leg_friction during the link loss: report-only, accepted below)
    texts = next(ln for ln in out.splitlines() if "STATUSTEXT: " in ln).split("STATUSTEXT: ", 1)[1].split("; ")
    link = [t for t in texts if t in ("TVC setpoints received", "TVC no setpoint for 1s: neutral", "TVC setpoints resumed")]
    assert link == ["TVC setpoints received", "TVC no setpoint for 1s: neutral", "TVC setpoints resumed"], texts
    assert "MAVLink: gimbal found" in out and "auv/tvc/state" in out
    assert (tmp_path / "demo.png").stat().st_size > 50_000
    # a step interrupted by a hold is no step response (tvc.tools.step_response): with the simulator starved (a CI
    # guest: 36 moments in 26 s when all three actuators went silent together) none may be left, and no steps plot
    steps = summary["step_response"]["steps"]
    starved = starved_ok and starved_moments(summary["timeline"])
    if starved:
        print(f"\n[starved] the demo's steps: {len(starved)} moments all actuators went silent, from {starved[0]:.2f} s")
    else:
        assert len(steps) >= 3
    if steps:
        assert (tmp_path / "demo-steps.png").stat().st_size > 30_000  # the script's steps, held ≥ 0.8 s even at 16 s
    states = [e["state"] for e in summary["timeline"] if e["event"] == "state"]
    assert states[0] == "enabling" and "active" in states and states[-1] == "stopped"
    if straight_to_active:
        assert states[:2] == ["enabling", "active"]
    # a starved loop (the guest's one CPU) may see an actuator silent for a moment; nothing else is a fault but the
    # rope the demo hangs in the duct in its last neutral hold: found, attributed to the duct, reported, not acted on
    faults = [e for e in summary["timeline"] if e["event"] == "fault" and e["kind"] != "silent"]
    if starved_ok:
        after_starving = starved_simulator_faults(summary["timeline"])
        faults = [e for e in faults if e not in after_starving]
        if after_starving:  # the service came back from it to fly the rest of the script
            last = max(e["t_s"] for e in after_starving)
            assert "active" in [e["state"] for e in summary["timeline"] if e["event"] == "state" and e["t_s"] > last], states
    if monitor_judged:
        assert ("duct_fouling", "report") in {(e["kind"], e["action"]) for e in faults}, faults
        assert "TVC duct fouled" in out and "duct_fouling" in summary["loads"]["findings"]
    # only load findings, and only reported: in the demo a leg's statistic came within 22 of its level 23 (see
    # docs/model-in-the-loop.md); a false leg finding is the detector's to fix (tests/unit/control/test_fouling.py)
    assert all(e["kind"] in ("duct_fouling", "leg_friction") and e["action"] == "report" for e in faults), faults
    assert "simulator: a rope catches the duct" in out and "STATUSTEXT:" in out
    if not monitor_judged:
        return
    # the propeller slows from 200 to 120 N as the steps begin: the load monitor's thrust follows it
    rec = read(sorted((tmp_path / "recordings").glob("*.mcap")))
    loads = [(t, m["thrust_n"]) for t, m in rec.messages["/tvc/loads"]]
    t0, t1 = loads[0][0], loads[-1][0]
    before = [v for t, v in loads if t < t0 + 0.3 * (t1 - t0)]
    after = [v for t, v in loads if t > t1 - 0.4 * (t1 - t0)]
    assert statistics.median(before) == pytest.approx(200.0, abs=15.0)
    assert statistics.median(after) == pytest.approx(120.0, abs=15.0)


def test_demo_in_one_process(tmp_path, capsys):
    out, summary = run_demo(tmp_path, 16)
    assert "virtual bus" in out
    # the load monitor's goals (the rope found, no false leg finding) are stated for its 50 Hz; a CI host that made
    # a fifth of the ticks late left it 27.6 Hz of slack, and then it found a false, report-only leg_friction and
    # missed the rope: judged here only at its rate (the detector's own tests are in virtual time, test_fouling.py)
    rate_hz = summary["loads"]["rate_hz"]
    with capsys.disabled():
        print(f"\n[report] demo in one process: load estimates at {rate_hz:.1f} Hz, findings {summary['loads']['findings']}")
    check(out, summary, tmp_path, 3.0, monitor_judged=rate_hz >= 45.0)
    assert not [e for e in summary["timeline"] if e["event"] == "fault" and e["kind"] == "silent"]  # booting is no fault


@pytest.mark.vcan
def test_demo_as_separate_processes_on_vcan(vcan, tmp_path, capsys):
    out, summary = run_demo(tmp_path, 24)
    faults = sorted({e["kind"] for e in summary["timeline"] if e["event"] == "fault"})
    with capsys.disabled():
        print(
            f"\n[report] tvc demo on vcan: alpha tracking RMS {summary['tracking_error_deg']['alpha_deg']['rms']:.2f}°, "
            f"beta {summary['tracking_error_deg']['beta_deg']['rms']:.2f}°, faults {faults}: "
            + "; ".join(
                f"{e['t_s']} s {e['kind']} leg {e.get('leg', '-')} {e.get('detail', '')}"
                for e in summary["timeline"]
                if e["event"] == "fault"
            )[:400]
        )
    assert "native vcan0, simulator and driver as separate processes" in out
    # the guest's one CPU, shared by four processes that start together, costs some tracking (measured 1.1°, in one
    # process 0.9°), and can starve the simulator for more than the 100 ms feedback timeout while they start: a
    # silent actuator then holds the service for a moment before it goes active; a CI guest once starved it for
    # 126 ms at 7.7 s, its watchdog held and leg 1 sagged to 299.05 mm (out_of_stroke, active again 0.17 s later):
    # what follows such a moment is the test machine's, and the service must come back from it
    # and the load monitor, off by default, is not shown over vcan: in the guest its halves wait for the loop's
    # slack, and a CI run found no rope (docs/model-in-the-loop.md): neither the rope nor the thrust is judged
    # there; what it finds is still only reported
    check(out, summary, tmp_path, 4.0, straight_to_active=False, monitor_judged=False, starved_ok=True)
