"""The CLI's JSON contract, run as a real process the way a person runs it."""

import csv
import json
import math
import os
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.parallel  # offline, no timing assertions: ./test runs it beside others (`tvc run`: test_service.py)


def tvc(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "tvc", *args], capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def test_ik_json():
    out = json.loads(tvc("ik", "--alpha-deg", "10", "--beta-deg", "0", "--json").stdout)
    assert out["legs_mm"] == pytest.approx([312.332702344587, 327.660164395752, 327.660164395752], abs=1e-9)
    assert len(out["p_mm"]) == 3 and len(out["R"]) == 3 and all(len(r) == 3 for r in out["R"])
    assert out["gamma_deg"] == pytest.approx(0.0, abs=1e-12)
    assert out["within_limits"] is True


def test_ik_outside_the_workspace_prints_and_fails():
    r = tvc("ik", "--alpha-deg", "20", "--beta-deg", "-20", "--json", check=False)
    assert r.returncode == 1
    out = json.loads(r.stdout)
    assert out["within_limits"] is False
    assert any("stroke_max_mm" in v for v in out["violations"])
    assert "outside the workspace" in r.stderr


def test_fk_json():
    out = json.loads(
        tvc("fk", "--legs-mm", "307.860560874504", "316.414707631069", "343.978916394031", "--json", check=False).stdout
    )
    assert out["alpha_deg"] == pytest.approx(15.0, abs=1e-8)
    assert out["beta_deg"] == pytest.approx(15.0, abs=1e-8)
    assert out["residual_mm"] < 1e-8
    assert set(out) >= {"alpha_deg", "beta_deg", "gamma_deg", "p_mm", "R", "residual_mm"}


def test_fk_without_solution_fails_clearly():
    r = tvc("fk", "--legs-mm", "100", "500", "300", check=False)
    assert r.returncode == 1 and r.stdout == ""
    assert "forward kinematics failed for legs 100, 500, 300 mm" in r.stderr and "no pose has them" in r.stderr
    r = tvc("fk", "--legs-mm", "1e300", "1e300", "1e300", check=False)  # in bounded time
    assert r.returncode == 1 and "no assembly mode on the home branch fits" in r.stderr


@pytest.mark.parametrize("bad", ["nan", "inf", "x"])
def test_non_finite_input_is_a_usage_error(bad):
    r = tvc("ik", "--alpha-deg", bad, "--beta-deg", "0", check=False)
    assert r.returncode == 2
    assert "finite number" in r.stderr or "not a number" in r.stderr


def test_statics_defaults_reproduce_the_reference_table():
    home = json.loads(tvc("statics", "--alpha-deg", "0", "--beta-deg", "0", "--json").stdout)
    tilted = json.loads(tvc("statics", "--alpha-deg", "20", "--beta-deg", "0", "--json").stdout)
    assert home["forces_n"] == pytest.approx([98.4099336402] * 3, abs=1e-6)
    assert tilted["forces_n"] == pytest.approx([115.1801746683, 84.1157672989, 84.1157672989], abs=1e-6)


def test_statics_options_change_the_loads():
    out = json.loads(
        tvc("statics", "--alpha-deg", "0", "--beta-deg", "0", "--gravity", "0", "-1", "0", "--thrust-n", "0", "--json").stdout
    )
    assert out["gravity_direction"] == [0.0, -1.0, 0.0]
    assert out["thrust_n"] == 0.0
    assert out["forces_n"][1] == pytest.approx(out["forces_n"][2], abs=1e-9)
    assert abs(out["forces_n"][0] - out["forces_n"][1]) > 1.0


def test_workspace_json_and_plot(tmp_path):
    png = tmp_path / "ws.png"
    out = json.loads(tvc("workspace", "--json", "--plot", str(png)).stdout)
    assert len(out["phi_deg"]) == len(out["max_tilt_deg"]) == 720
    assert out["min_max_tilt_deg"] == pytest.approx(16.63, abs=0.01)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_check_config_prints_the_effective_configuration():
    out = json.loads(tvc("check-config", "--json").stdout)
    assert out["config"]["geometry"]["platform_radius_mm"] == 60.0
    assert out["config"]["control"]["rate_hz"] > 0


def test_analyze_writes_every_figure_with_numbers(tmp_path):
    r = tvc("analyze", "--out", str(tmp_path), "--json")
    index = (tmp_path / "index.md").read_text()
    for fig in (
        "fig05",
        "fig06",
        "fig07",
        "fig08",
        "fig10",
        "fig11",
        "fig14",
        "fig15",
        "fig16",
        "fig17",
        "fig18",
        "fig20",
        "fig24",
        "fig25",
        "workspace",
    ):
        pngs = list(tmp_path.glob(f"{fig}*.png"))
        assert pngs and all(p.stat().st_size > 10_000 for p in pngs), fig
        assert fig in index
    with (tmp_path / "fig07_legs_circle.csv").open() as f:
        rows = list(csv.DictReader(f))
    lengths = [float(r[k]) for r in rows for k in ("L1_mm", "L2_mm", "L3_mm")]
    assert min(lengths) == pytest.approx(302.90, abs=0.01) and max(lengths) == pytest.approx(343.54, abs=0.01)
    with (tmp_path / "fig18_forces_buoyancy.csv").open() as f:
        first = next(csv.DictReader(f))
    assert float(first["F1_n"]) == pytest.approx(98.41, abs=1.0)  # t = 0 is home, inertia adds little
    assert not math.isnan(float(first["F2_n"]))
    pid, ff = json.loads(r.stdout)[
        "closed_loop"
    ]  # Fig. 24/25 through the simulator (tests/integration/test_closed_loop_figures.py)
    assert (pid["feedforward"], ff["feedforward"]) == (False, True)
    assert ff["reach_overshoot_deg"] < pid["reach_overshoot_deg"] and pid["length_error_max_mm"] < 1.5


@pytest.mark.parametrize("command", [[sys.executable, "-m", "tvc", "sim"], [sys.executable, "-m", "firmware_sim"]])
def test_the_simulator_as_fast_as_possible_from_both_entry_points(command):
    r = subprocess.run([*command, "--offline", "--duration-s", "2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["sim_duration_s"] == pytest.approx(2.5, abs=0.01) and out["physics_rate_hz"] == 1000.0
    # (how much faster than real time it runs is the host's: reported, a benchmark's figure, not judged here)
    assert out["real_time_factor"] > 0.0 and out["length_error_rms_mm"] < 5.0
    assert out["legs_min_mm"] > 299.0 and out["legs_max_mm"] < 342.5  # within the end stops


def test_the_simulator_refuses_the_udp_multicast_interface():
    r = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--interface", "udp_multicast", "--channel", "x"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "udp_multicast" in r.stderr


def test_version_names_the_package_version():
    from tvc import __version__

    r = tvc("--version")
    assert r.stdout.strip() == f"tvc {__version__}"


def test_a_closed_pipe_ends_quietly():
    """`tvc ik ... | head -2` where the reader has gone before tvc writes: no traceback, exit 0."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write now fails with EPIPE
    try:
        r = subprocess.run(
            [sys.executable, "-m", "tvc", "ik", "--alpha-deg", "5", "--beta-deg", "0"],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
        )
    finally:
        os.close(write_end)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""


STUCK_THREAD = (
    "import threading, time, sys; threading.Thread(target=time.sleep, args=(60,), name='stuck').start(); "
    "from tvc.tools.cli import entry; entry(sys.argv[1:])"
)


def test_the_process_exits_with_mains_status_and_names_a_thread_left_alive():
    """The entry skips interpreter finalisation: a thread that outlives the command is logged, does not hold the exit."""
    t0 = time.monotonic()
    ok = subprocess.run(
        [sys.executable, "-c", STUCK_THREAD, "ik", "--alpha-deg", "5", "--beta-deg", "0", "--json"],
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert time.monotonic() - t0 < 30  # not the thread's 60 s, which a normal exit would wait for
    assert ok.returncode == 0 and json.loads(ok.stdout)["legs_mm"][0] == pytest.approx(317.345, abs=1e-3)
    left = [json.loads(ln) for ln in ok.stderr.splitlines() if '"threads_left"' in ln]
    assert [(e["threads"], e["exit"]) for e in left] == [(["stuck"], 0)]
    usage = subprocess.run([sys.executable, "-c", STUCK_THREAD, "ik"], capture_output=True, text=True, timeout=50)
    assert usage.returncode == 2 and "required: --alpha-deg" in usage.stderr
