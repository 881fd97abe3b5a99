"""`tvc demo`, the README's main job: in one process here, as separate processes on vcan."""

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.support.response import DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG
from tvc.tools.demo_flight import demo_script

TVC = [sys.executable, "-m", "tvc"]
RECOVER_S = 5.0  # a hold for silent legs ends when they are heard again: well within this, on any host


def run_demo(tmp_path, seconds, as_json=False):
    r = subprocess.run(
        [*TVC, "demo", "--out", str(tmp_path), "--duration-s", str(seconds), *(["--json"] if as_json else [])],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    if not as_json:
        return r.stdout, summary
    (line,) = r.stdout.splitlines()  # with --json: one JSON object on stdout, the progress on stderr
    out = json.loads(line)
    assert out["summary"]["topics"] == summary["topics"] and out["log"].endswith("tvc.log")
    return r.stderr, summary, out


def check(out, summary, tmp_path, recovers=True):
    """What holds on any host: the run, its progress, its files, the link loss in order, the states, and that every
    fault the service acted on was followed by its return to active. The figures (tracking, the rope found, the
    thrust followed, the steps) are the virtual-time flight's: tests/unit/control/test_demo_flight.py."""
    assert "tvc demo:" in out and "link loss" in out and "paper circle" in out  # progress is shown
    assert all(summary["closed"].values()) and summary["topics"]["/tvc/state"]["messages"] > 100
    # the link loss in the autopilot's STATUSTEXTs, in order; a load finding's text may come between them
    texts = next(ln for ln in out.splitlines() if "STATUSTEXT: " in ln).split("STATUSTEXT: ", 1)[1].split("; ")
    link = [t for t in texts if t in ("TVC setpoints received", "TVC no setpoint for 1s: neutral", "TVC setpoints resumed")]
    assert link == ["TVC setpoints received", "TVC no setpoint for 1s: neutral", "TVC setpoints resumed"], texts
    assert "MAVLink: gimbal found" in out and "auv/tvc/state" in out
    assert "simulator: the propeller slows" in out and "simulator: a rope catches the duct" in out
    assert (tmp_path / "demo.png").stat().st_size > 50_000
    timeline = summary["timeline"]
    states = [e["state"] for e in timeline if e["event"] == "state"]
    assert states[0] == "enabling" and "active" in states and states[-1] == "stopped", states
    # load findings are only reported; any other fault (a silent leg: the simulator's process starved by the host)
    # is one the service came back from, to active, unless the stop came within RECOVER_S of it
    faults = [e for e in timeline if e["event"] == "fault"]
    load = [e for e in faults if e["kind"] in ("duct_fouling", "leg_friction")]
    assert all(e["action"] == "report" for e in load), load
    stop_s = min(e["t_s"] for e in timeline if e["event"] == "state" and e["state"] in ("stopping", "stopped"))
    last_active_s = max(e["t_s"] for e in timeline if e["event"] == "state" and e["state"] == "active")
    late = [e for e in faults if e not in load and last_active_s < e["t_s"] < stop_s - RECOVER_S]
    assert not recovers or late == [], (late, states)


@pytest.fixture(scope="module")
def demo_in_one_process(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("demo")
    out, summary, as_json = run_demo(tmp_path, 16, as_json=True)
    return tmp_path, out, summary, as_json


def test_demo_in_one_process(demo_in_one_process):
    tmp_path, out, summary, as_json = demo_in_one_process
    assert "virtual bus" in out
    check(out, summary, tmp_path)
    # its JSON: the driver's end as tvc run --json tells it (the adapters all sound, nothing latched)
    service = as_json["service"]
    assert service["state"] == "stopped" and service["estop_latched"] is False and service["critical_lost"] is False
    assert {a["name"] for a in service["adapters"]} >= {"can", "mavlink", "zenoh", "mcap"}
    assert all(a["state"] == "ok" for a in service["adapters"]), service["adapters"]
    assert "/tvc/loads" in summary["topics"] and summary["loads"]["estimates"] > 0  # the load monitor ran


def test_review_finds_the_demo_s_steps_and_loads_in_its_recording(demo_in_one_process):
    """`tvc review` of the demo's recording (real time): the steps it finds are the script's, in order, where they
    were flown, with consistent figures in its text, its JSON and a plot, and the loads likewise. That it finds all
    of them, and their figures' values, is the virtual-time flight's (tests/unit/control/test_demo_flight.py): a
    host that starves the simulator in the demo's process interrupts a step with a hold, and a step interrupted by
    a hold is no step response (tvc.tools.step_response)."""
    tmp_path, _, _, _ = demo_in_one_process
    files = sorted((tmp_path / "recordings").glob("*.mcap"))
    png = tmp_path / "review.png"
    r = subprocess.run(
        [*TVC, "review", *map(str, files), "--json", "--plot", str(png)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    sr = summary["step_response"]
    assert sr["setpoint_source"] == "/tvc/setpoints"
    assert sr["state_period_s"] == pytest.approx(0.05, rel=0.05)  # the recording's 20 Hz, on the loop's clock
    steps = sr["steps"]
    expected = [*DEMO_STEPS_DEG, FINAL_NEUTRAL_DEG]
    scale = 16.0 / demo_script().duration_s
    script_s = np.cumsum([0.0, 3.0, 3.0, 6.0, 3.0]) * scale  # the steps' times after the first: 3 s each, the loss 6 s
    found = [next(k for k, d in enumerate(expected) if s["final_deg"] == pytest.approx(d, abs=0.2)) for s in steps]
    assert found == sorted(set(found)), (found, steps)  # the script's, each once, in order
    if steps:
        t0 = steps[0]["t_s"] - script_s[found[0]]
        assert [s["t_s"] - t0 for s in steps] == pytest.approx([script_s[k] for k in found], abs=0.15)
    for s in steps:
        assert s["overshoot_pct"] == pytest.approx(100 * s["overshoot_deg"] / s["size_deg"])
        assert 0.0 < s["rise_s"] < s["limited_arrival_s"] + 1.0
        s05, s02 = s["settling"]
        if s02["from_setpoint_s"] is not None:
            assert s05["from_setpoint_s"] <= s02["from_setpoint_s"]
            assert s02["from_setpoint_s"] - s02["from_limited_s"] == pytest.approx(s["limited_arrival_s"])
    text = subprocess.run([*TVC, "review", *map(str, files)], capture_output=True, text=True, timeout=120).stdout
    assert f"step responses: {len(steps)} " in text and text.count("overshoot ") == len(steps)
    assert not steps or (tmp_path / "review-steps.png").stat().st_size > 30_000
    # the recorded loads (the load monitor on): summarized as the recording holds them and drawn into OUT-loads.png
    loads = summary["loads"]
    print(f"[report] recorded loads: {loads}")
    assert loads["estimates"] == summary["topics"]["/tvc/loads"]["messages"] > 0
    assert 0.0 < loads["rate_hz"] <= 52.0  # 50 Hz at most; below it where the host left the loop no slack
    assert 100.0 < loads["thrust_n"]["mean"] < 210.0  # the propeller's 200 N, then 120 N
    raised = {e["kind"] for e in summary["timeline"] if e["event"] == "fault"} & {"duct_fouling", "leg_friction"}
    assert loads["findings"] == sorted(raised)
    assert summary["plot_loads"] == str(tmp_path / "review-loads.png")
    assert (tmp_path / "review-loads.png").stat().st_size > 50_000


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
    # the guest's one CPU is shared by four processes, and the guest by the host's load: its simulator, a process
    # of its own, may stay silent for seconds and the service hold meanwhile (its return is judged in one process,
    # above, and by the vcan scenarios). The load monitor, off by default, is not judged over vcan
    check(out, summary, tmp_path, recovers=False)
