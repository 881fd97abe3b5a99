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


def check(out, summary, tmp_path, rms_bound_deg, straight_to_active=True, monitor_judged=True):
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
    assert (tmp_path / "demo-steps.png").stat().st_size > 30_000  # the script's steps, held ≥ 0.8 s even at 16 s
    assert len(summary["step_response"]["steps"]) >= 3
    states = [e["state"] for e in summary["timeline"] if e["event"] == "state"]
    assert states[0] == "enabling" and "active" in states and states[-1] == "stopped"
    if straight_to_active:
        assert states[:2] == ["enabling", "active"]
    # a starved loop (the guest's one CPU) may see an actuator silent for a moment; nothing else is a fault but the
    # rope the demo hangs in the duct in its last neutral hold: found, attributed to the duct, reported, not acted on
    faults = [e for e in summary["timeline"] if e["event"] == "fault" and e["kind"] != "silent"]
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


def test_demo_in_one_process(tmp_path):
    out, summary = run_demo(tmp_path, 16)
    assert "virtual bus" in out
    check(out, summary, tmp_path, 3.0)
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
    # silent actuator then holds the service for a moment before it goes active
    # and the load monitor, off by default, is not shown over vcan: in the guest its halves wait for the loop's
    # slack, and a CI run found no rope (docs/model-in-the-loop.md): neither the rope nor the thrust is judged
    # there; what it finds is still only reported
    check(out, summary, tmp_path, 4.0, straight_to_active=False, monitor_judged=False)
