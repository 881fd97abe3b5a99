"""Issue 25.3 end to end, in real time: `tvc commission --with-sim` writes the residual map beside the parameters and
`tvc run --with-sim` loads it (its log and its ``--json`` report say so); a configuration it was not made for is a
warning naming the field, and the service runs without it. The file and the reports are checked, not timing
(detection times, and damaged files, are tests/unit/control/test_commissioning.py's)."""

from __future__ import annotations

import json
import subprocess
import sys

from tvc.io import residual_file

# a small sweep (±3°, rows only: about 6 s of flight); recording and Zenoh off, the state below tmp_path
SWEEP = ("--reach-deg", "3", "--speed-deg-s", "15", "--passes", "1")


def _config(tmp_path, extra: str = "") -> str:
    path = tmp_path / "tvc.toml"
    path.write_text(f'[mavlink]\nstate_dir = "{tmp_path / "state"}"\n[telemetry]\nrecord = false\nzenoh_enabled = false\n{extra}')
    return str(path)


def tvc(*args: str) -> tuple[dict, list[dict], subprocess.CompletedProcess[str]]:
    r = subprocess.run([sys.executable, "-m", "tvc", *args], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, (r.stdout, r.stderr[-2000:])  # one JSON object
    events = [json.loads(ln) for ln in r.stderr.splitlines() if ln.startswith("{")]
    return json.loads(lines[0]), events, r


def test_commission_writes_the_map_and_the_service_loads_it_or_names_the_field_that_differs(tmp_path):
    config = _config(tmp_path)
    out, _, r = tvc("commission", "--config", config, "--with-sim", *SWEEP, "--json")
    assert r.returncode == 0 and out["exit"] == 0 and out["written"], (out, r.stderr[-2000:])
    path = tmp_path / "state" / residual_file.FILE_NAME
    assert out["path"] == str(path) and not out["findings"] and out["estimates"] > 100
    record = residual_file.read(path)  # typed, validated
    assert record.config_hash == out["config_hash"] == residual_file.fields_hash(record.fields)
    assert record.commissioning.with_sim and record.commissioning.nodes_frozen == out["nodes_frozen"] >= 1
    assert sum(w > 0 for w in record.map.weight) == out["nodes_learned"] >= out["nodes_frozen"]
    assert "detector.window_s" in {f.key for f in record.fields}

    run, events, r = tvc("run", "--config", config, "--with-sim", "--no-mavlink", "--duration-s", "1", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    report = run["residual_map"]
    assert report["status"] == "loaded" and report["config_hash"] == out["config_hash"], report
    assert report["nodes_frozen"] == out["nodes_frozen"] and report["path"] == str(path)
    assert [e["config_hash"] for e in events if e["event"] == "residual_map_loaded"] == [out["config_hash"]]

    other = _config(tmp_path, "[platform]\nthrust_n = 180.0\n")
    run, events, r = tvc("run", "--config", other, "--with-sim", "--no-mavlink", "--duration-s", "1", "--json")
    assert r.returncode == 0 and run["exit"] == 0 and run["state"] == "stopped", r.stderr[-2000:]
    assert run["residual_map"]["status"] == "rejected" and run["residual_map"]["field"] == "platform.thrust_n"
    warned = [e for e in events if e["event"] == "residual_map_rejected"]
    assert len(warned) == 1 and warned[0]["level"] == "warning" and warned[0]["field"] == "platform.thrust_n", warned
    assert "200.0 in the file, 180.0 in the configuration" in warned[0]["detail"]


def test_commission_without_the_simulator_inputs_it_needs_is_a_usage_error(tmp_path):
    out, _, r = tvc("commission", "--config", _config(tmp_path), "--extra-load", "lateral:20:0", "--json")
    assert r.returncode == 2 and out["exit"] == 2 and "--with-sim" in out["error"]
    out, _, r = tvc("commission", "--config", _config(tmp_path), "--with-sim", "--reach-deg", "2", "--step-deg", "3", "--json")
    assert r.returncode == 2 and "step_deg <= reach_deg" in out["error"]
    assert not (tmp_path / "state" / residual_file.FILE_NAME).exists()
