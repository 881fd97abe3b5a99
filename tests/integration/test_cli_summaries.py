"""Every ``--json`` summary is written in every end state: faults active, the e-stop latched, adapters failed, and
the ends without a result (bad input, nothing to reach, a file that is not a recording)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
import uuid

import pytest

from tests.support.waits import until


def tvc(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tvc", *args], capture_output=True, text=True, timeout=timeout_s)


def one_json(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, stdout  # one JSON object, nothing else
    return json.loads(lines[0])


def free_port(kind: int) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_run_json_with_faults_active_and_the_estop_latched(tmp_path):
    """`tvc run` as a process with no actuators on its bus: silent at the end; e-stopped by SIGUSR1 meanwhile."""
    log = tmp_path / "tvc.log"
    argv = [sys.executable, "-m", "tvc", "run", "--interface", "virtual", "--channel", f"nobody-{uuid.uuid4().hex[:8]}"]
    argv += ["--no-mavlink", "--duration-s", "4", "--record-dir", str(tmp_path), "--json"]
    with log.open("w") as err:
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        assert until(lambda: '"event": "started"' in log.read_text(), 60.0), log.read_text()
        p.send_signal(signal.SIGUSR1)
        stdout, _ = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 0, log.read_text()
    out = one_json(stdout)
    assert out["exit"] == 0 and out["error"] is None and out["state"] == "stopped"
    assert out["faults"] == ["silent", "silent", "silent"]
    assert [(f["kind"], f["leg"]) for f in out["fault_details"]] == [("silent", 0), ("silent", 1), ("silent", 2)]
    assert out["estop_latched"] is True and out["critical_lost"] is False
    assert {a["name"]: a["state"] for a in out["adapters"]} == {"can": "ok", "mcap": "ok", "zenoh": "ok"}
    assert out["ticks"] >= 100


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the threads made to die
def test_run_json_with_adapters_failed(tmp_path, monkeypatch, capsys):
    from tvc.io.mavlink.device import GimbalDevice
    from tvc.io.recorder import McapRecorder
    from tvc.tools.cli import main

    def boom(self) -> None:
        raise RuntimeError("injected")

    monkeypatch.setattr(GimbalDevice, "_beat", boom)  # the device dies at its first cycle
    monkeypatch.setattr(McapRecorder, "_beat", boom)  # and every recorder, the restarted ones too
    monkeypatch.setattr("tvc.service.app.install_signal_handlers", lambda service: None)  # pytest's own stay
    config = tmp_path / "fast.toml"
    config.write_text("[adapters]\nrestart_backoff_s = 0.2\nrestart_backoff_max_s = 0.4\n")
    port = free_port(socket.SOCK_DGRAM)
    start = time.monotonic()
    rc = main(
        [
            "run", "--config", str(config), "--with-sim", "--mavlink", f"udpin:127.0.0.1:{port}",
            "--duration-s", "3", "--record-dir", str(tmp_path / "rec"), "--json",
        ]
    )  # fmt: skip
    assert time.monotonic() - start < 60.0
    out = one_json(capsys.readouterr().out)
    assert rc == 0 and out["exit"] == 0 and out["state"] == "stopped"
    adapters = {a["name"]: a for a in out["adapters"]}
    assert out["critical_lost"] is True
    assert adapters["mavlink"]["state"] == "dead" and adapters["mavlink"]["critical"] is True
    assert adapters["mavlink"]["error"] == "RuntimeError: injected"
    assert adapters["mcap"]["critical"] is False and adapters["mcap"]["restarts"] >= 2 and adapters["mcap"]["failures"] >= 2
    assert adapters["can"]["state"] == "ok" and adapters["zenoh"]["state"] == "ok"
    # the stop ends every fault's hold on the tick: the last faults seen are the driver's own at the stop
    assert out["error"] is None and isinstance(out["fault_details"], list)


def test_the_ends_without_a_result_are_json_too(tmp_path, capsys):
    """One as a process; the others through ``main`` in this process (the same code but the process's exit)."""
    from tvc.tools.cli import main

    r = tvc("run", "--interface", "udp_multicast", "--json")
    out = one_json(r.stdout)
    assert r.returncode == 2 and out["exit"] == 2 and "udp_multicast" in out["error"]
    cases = [
        (["review", str(tmp_path / "none.mcap"), "--json"], 2, "none.mcap"),
        (
            ["estop", "--zenoh-connect", f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}", "--timeout-s", "0.5", "--json"],
            1,
            "127.0.0.1",
        ),
        (["run", "--thrust", "0:0,2:100", "--no-mavlink", "--json"], 2, "--with-sim"),  # a load without the simulator
        (["ik", "--alpha-deg", "5", "--beta-deg", "0", "--config", str(tmp_path / "missing.toml"), "--json"], 2, "missing.toml"),
    ]
    for argv, rc, named in cases:
        assert main(argv) == rc, argv
        out = one_json(capsys.readouterr().out)
        assert out["exit"] == rc and named in out["error"], (argv, out)
