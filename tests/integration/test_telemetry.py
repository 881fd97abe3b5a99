"""Telemetry for real: a Zenoh router process and sessions on loopback, MCAP files read back, kill -9, a full disk."""

import csv
import itertools
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter

import jsonschema
import pytest
from mcap.reader import make_reader

from tests.support.loop_health import Mark, assert_never_held
from tests.support.rig import RunningService
from tests.support.waits import until
from tests.support.zenoh_router import client_session, free_tcp_port, start_router
from tvc.io.telemetry import SCHEMA_VERSION


class Service(RunningService):
    """The service with simulated actuators and the circle script, telemetry to a Zenoh router on ``port``."""

    def __init__(self, tmp_path, port, script_name="circle", **telemetry):
        tel = {
            "zenoh_mode": "client",
            "zenoh_connect": [f"tcp/127.0.0.1:{port}"],
            "record_dir": str(tmp_path / "rec"),
            **telemetry,
        }
        overrides = {"telemetry": tel, "mavlink": {"enabled": False}, "control": {"load_monitor": True}}
        super().__init__(tmp_path, overrides, script_name=script_name)


@pytest.fixture
def router():
    port = free_tcp_port()
    p = start_router(port)
    yield port, p
    p.kill()
    p.wait()
    p.stdout.close()


def wait_state(svc, state, timeout_s):
    until(lambda: svc.service.core.state.value == state, timeout_s, poll_s=0.02)
    return svc.service.core.state.value


def test_zenoh_keys_rates_liveliness_and_queries(tmp_path, router):
    port, _ = router
    sub_session = client_session(port)
    got = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append((time.monotonic(), sample.payload.to_bytes()))

    sub = sub_session.declare_subscriber("auv/tvc/**", on_sample)
    with Service(tmp_path, port) as svc:
        assert wait_state(svc, "active", 30.0) == "active"
        assert until(lambda: got.get("auv/tvc/state"), 30.0)  # the subscription is through
        with lock:
            got.clear()
            produced = svc.service.stats.loads_records, svc.service.mailbox.accepted
        window_start = time.monotonic()
        time.sleep(2.5)
        # and until the load monitor, which works only in the loop's slack, made a few estimates
        assert until(lambda: svc.service.stats.loads_records >= produced[0] + 5, 60.0)
        with lock:
            window_s = time.monotonic() - window_start
            snapshot = {k: list(v) for k, v in got.items()}
            produced = svc.service.stats.loads_records - produced[0], svc.service.mailbox.accepted - produced[1]
        alive = list(sub_session.liveliness().get("auv/tvc/alive", timeout=2.0))
        state_replies = list(sub_session.get("auv/tvc/query/state", timeout=2.0))
        config_replies = list(sub_session.get("auv/tvc/query/config", timeout=2.0))
        schema_replies = list(sub_session.get("auv/tvc/query/schemas", timeout=2.0))
    sub.undeclare()
    sub_session.close()
    # what the loop produced reaches the subscriber, on the loop's clock: state, legs and tf every 50 ms of the ticks'
    # stamps (20 Hz), every setpoint the mailbox took and every load estimate (a message or two in flight at either
    # end of the window). The rates in wall time are the host's: the benchmark measures them (docs/benchmarks.md)
    stamps_ms = [json.loads(p)["stamp_ns"] / 1e6 for _, p in snapshot["auv/tvc/state"]]
    # (a stall of the loop longer than a period restarts the schedule: a slot or so lost; exactly in virtual time,
    # tests/unit/test_telemetry_schemas.py)
    assert statistics.median(b - a for a, b in itertools.pairwise(stamps_ms)) == pytest.approx(50.0, abs=5.0)
    slots = (stamps_ms[-1] - stamps_ms[0]) / 50.0 + 1
    assert 0.8 * slots <= len(stamps_ms) <= slots + 1, (len(stamps_ms), slots)
    assert all(len(snapshot[f"auv/tvc/{k}"]) == pytest.approx(len(stamps_ms), abs=2) for k in ("legs", "tf", "scene"))
    loads_produced, setpoints_produced = produced
    assert loads_produced > 0 and len(snapshot["auv/tvc/loads"]) == pytest.approx(loads_produced, abs=3)  # tvc.Loads
    assert setpoints_produced > 0 and len(snapshot["auv/tvc/setpoints"]) == pytest.approx(setpoints_produced, abs=3)
    assert 1 <= len(snapshot["auv/tvc/counters"]) <= window_s + 2  # 1 Hz
    state = json.loads(snapshot["auv/tvc/state"][-1][1])
    assert state["state"] == "active" and len(state["legs_measured_mm"]) == 3 and "estimate" in state
    assert set(state) >= {
        "setpoint",
        "limited",
        "estimate",
        "legs_target_mm",
        "forces_n",
        "actuators",
        "faults",
        "loop",
        "rejected",
    }
    tf = json.loads(snapshot["auv/tvc/tf"][-1][1])
    assert tf["parent_frame_id"] == "tvc_base" and tf["translation"]["z"] == pytest.approx(0.33, abs=0.005)
    assert len(alive) == 1 and str(alive[0].ok.key_expr) == "auv/tvc/alive"
    queried = json.loads(state_replies[0].ok.payload.to_string())
    assert queried["state"] in ("active", "stopping")
    assert json.loads(config_replies[0].ok.payload.to_string())["geometry"]["platform_radius_mm"] == 60.0
    served = json.loads(schema_replies[0].ok.payload.to_string())
    assert served["schema_version"] == SCHEMA_VERSION and served["keys"]["scene"]["name"] == "foxglove.SceneUpdate"
    for key, samples in snapshot.items():  # Zenoh carries the recording's messages: the same schemas
        name = key.removeprefix("auv/tvc/")
        validator = jsonschema.Draft7Validator(served["keys"][name]["schema"])
        for _, payload in samples:
            validator.validate(json.loads(payload))


def estop_cli(port, *args):
    return subprocess.run(
        [sys.executable, "-m", "tvc", "estop", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--json", *args],
        capture_output=True,
        text=True,
        timeout=30,
    )


def test_estop_and_clear_over_zenoh_with_the_cli(tmp_path, router):
    port, _ = router
    # no script: at neutral (the circle at the reach's edge and a loop stalled by the host can latch out_of_stroke,
    # the stalls' limit: docs/model-in-the-loop.md, "Stalls"; not what the commands do)
    with Service(tmp_path, port, script_name=None) as svc:
        assert wait_state(svc, "active", 30.0) == "active"
        r = estop_cli(port)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["replies"][0]["command"] == "estop" and json.loads(r.stdout)["replies"][0]["accepted"]
        assert wait_state(svc, "estop", 10.0) == "estop"
        beats = lambda: [b.state.name for b in svc.service.status().heartbeats]  # noqa: E731
        assert until(lambda: beats() == ["ESTOP"] * 3, 10.0), beats()  # the actuators themselves are e-stopped
        assert svc.service.core.state.value == "estop"  # latched
        r = estop_cli(port, "--clear")
        assert r.returncode == 0 and json.loads(r.stdout)["replies"][0]["state"] == "estop"
        assert wait_state(svc, "active", 20.0) == "active"
    with Service(tmp_path, port, script_name=None, zenoh_commands=False) as svc:
        assert wait_state(svc, "active", 30.0) == "active"
        r = estop_cli(port, "--timeout-s", "1")
        assert r.returncode == 1 and "no service answered auv/tvc/cmd/estop" in r.stderr
        # not e-stopped (a starved in-process simulator may make its legs silent for a moment: hold, then back)
        assert not svc.service.core.estop_latched and wait_state(svc, "active", 20.0) == "active"


def test_no_router_at_start_counts_what_could_not_be_sent_and_connects_when_it_comes(tmp_path):
    port = free_tcp_port()
    with Service(tmp_path, port) as svc:
        zenoh_io = lambda: svc.service.status().io.zenoh  # noqa: E731
        assert until(lambda: svc.service.status() is not None and zenoh_io().unsent > 40, 30.0)  # the 20 Hz state alone
        io = zenoh_io()
        assert io.open is False and io.published == 0
        assert wait_state(svc, "active", 30.0) == "active"
        router = start_router(port)
        try:
            assert until(lambda: zenoh_io().open and zenoh_io().published > 0, 30.0, poll_s=0.05)
            io = zenoh_io()
        finally:
            router.kill()
            router.wait()
            router.stdout.close()
    assert io.open is True and io.published > 0


def test_router_killed_and_restarted_under_a_running_service(tmp_path):
    port = free_tcp_port()
    router = start_router(port)
    with Service(tmp_path, port) as svc:
        assert wait_state(svc, "active", 30.0) == "active"
        assert until(lambda: svc.service.status().io.zenoh.published > 0, 30.0)
        killed = Mark.of(svc.service.stats)
        router.kill()
        router.wait()
        router.stdout.close()
        time.sleep(2.0)
        # the loop did not wait on the dead router (the late-tick fraction with the router down is a benchmark's,
        # tests/bench/run.py --service, not this test's); the thruster does not care
        assert_never_held(svc.service.stats, killed)
        assert wait_state(svc, "active", 20.0) == "active"
        router = start_router(port)
        session = client_session(port)
        got = []
        sub = session.declare_subscriber("auv/tvc/state", lambda s: got.append(time.monotonic()))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and len(got) < 10:
            time.sleep(0.1)
        assert len(got) >= 10, "no state after the router came back"
        reconnect_s = got[0] - t0
        sub.undeclare()
        session.close()
    router.kill()
    router.wait()
    router.stdout.close()
    print(f"[report] zenoh router restart: state flowing again {reconnect_s:.1f} s after the router returned")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A closed recording of the service flying the circle, the CAN frames too, 600 ticks of it once active
    (3 s at 200 Hz): read back below and reviewed."""
    tmp_path = tmp_path_factory.mktemp("recorded")
    port = free_tcp_port()
    router = start_router(port)
    try:
        with Service(tmp_path, port, record_can=True) as svc:
            assert wait_state(svc, "active", 30.0) == "active"
            ticks = svc.service.stats.ticks
            assert until(lambda: svc.service.stats.ticks >= ticks + 600, 60.0)
    finally:
        router.kill()
        router.wait()
        router.stdout.close()
    return tmp_path, sorted((tmp_path / "rec").glob("*.mcap"))


def test_mcap_file_reads_back_with_foxglove_schemas(recorded):
    _, files = recorded
    assert len(files) == 1
    with files[0].open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        topics = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        by_topic = {topics_name: counts.get(c.id, 0) for topics_name, c in topics.items()}
        tf = next(json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/tf"]))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        validators, checked, state_times = {}, Counter(), []
        for schema, channel, message in reader.iter_messages():  # every message against its channel's own schema
            if channel.id not in validators:
                validators[channel.id] = jsonschema.Draft7Validator(json.loads(schema.data))
            validators[channel.id].validate(json.loads(message.data))
            checked[channel.topic] += 1
            if channel.topic == "/tvc/state":
                state_times.append(message.log_time)
    assert {"foxglove.FrameTransform", "tvc.State", "tvc.Legs", "tvc.Event", "tvc.Setpoint", "tvc.CanFrame"} <= schemas
    assert {"foxglove.Log", "foxglove.SceneUpdate"} <= schemas and {"/tvc/log", "/tvc/scene"} <= set(topics)
    assert all(c.message_encoding == "json" for c in topics.values())
    assert by_topic["/tvc/state"] > 40 and by_topic["/tf"] > 40 and by_topic["/tvc/can"] > 500
    assert by_topic["/tvc/scene"] > 40 and by_topic["/tvc/log"] >= 2  # enabling, active
    assert set(tf) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert sum(v * v for v in tf["rotation"].values()) == pytest.approx(1.0, abs=1e-9)
    assert dict(checked) == {t: n for t, n in by_topic.items() if n}
    assert metadata["tvc"]["schema_version"] == str(SCHEMA_VERSION)
    assert topics["/tvc/state"].metadata == {"schema_version": str(SCHEMA_VERSION)}
    rate_hz = (len(state_times) - 1) / ((state_times[-1] - state_times[0]) / 1e9)
    print(f"[report] recorded /tvc/state at {rate_hz:.3f} Hz over {len(state_times)} messages")
    # on the loop's clock; a stall of it longer than a period restarts the schedule (1 % over 60 s of a jittery loop:
    # the virtual-time test of the hub, tests/unit/test_telemetry_schemas.py)
    assert rate_hz == pytest.approx(20.0, rel=0.2)


def test_kill_9_leaves_a_readable_file_and_review_says_it_was_not_closed(tmp_path):
    with (tmp_path / "run.log").open("w") as log:
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tvc",
                "run",
                "--with-sim",
                "--script",
                "circle",
                "--no-mavlink",
                "--record-dir",
                str(tmp_path / "rec"),
            ],
            stderr=log,
            cwd=tmp_path,
        )
    assert until(lambda: list((tmp_path / "rec").glob("*.mcap")), 60.0, poll_s=0.1)
    time.sleep(3.0)
    killed_at_ns = time.time_ns()
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    r = subprocess.run([sys.executable, "-m", "tvc", "review", *map(str, files), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["closed"] == {str(files[0]): False}
    assert summary["topics"]["/tvc/state"]["messages"] > 10
    from tvc.io.recorder import read

    last = read(files).messages["/tvc/state"][-1][0]
    # everything older than about a second before the kill is there (the recorder flushes twice a second; a host
    # that starves its thread makes it later, generously bounded here)
    assert (killed_at_ns - last) / 1e9 < 3.0
    text = subprocess.run([sys.executable, "-m", "tvc", "review", *map(str, files)], capture_output=True, text=True).stdout
    assert "NOT CLOSED" in text


def test_review_summary_plot_csv_and_refusals(recorded, tmp_path):
    _, files = recorded
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tvc",
            "review",
            *map(str, files),
            "--plot",
            str(tmp_path / "p.png"),
            "--csv",
            str(tmp_path / "csv"),
            "--layout-png",
            str(tmp_path / "layout.png"),
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    s = json.loads(r.stdout)
    assert s["closed"][str(files[0])] is True and s["duration_s"] > 3.0
    # the tracking error reported (its figures are the virtual-time tests': the paper circle to 0.08° RMS,
    # tests/unit/control/test_load_feedforward.py)
    assert all(s["tracking_error_deg"][axis]["rms"] >= 0.0 for axis in ("alpha_deg", "beta_deg"))
    assert [e["state"] for e in s["timeline"] if e["event"] == "state"][:2] == ["enabling", "active"]
    assert (tmp_path / "p.png").stat().st_size > 30_000
    assert (tmp_path / "layout.png").stat().st_size > 100_000 and s["layout_png"] == str(tmp_path / "layout.png")
    with (tmp_path / "csv" / "state.csv").open() as f:
        rows = [r for r in csv.DictReader(f)]
    active = [r for r in rows if r["state"] == "active"]
    assert len(rows) > 40 and len(active) > 20
    assert [active[-1][f"actuator{k}_state"] for k in (1, 2, 3)] == ["ENABLED"] * 3  # the firmware states over time
    assert [rows[0][f"actuator{k}_state"] for k in (1, 2, 3)] != ["ENABLED"] * 3  # before the enable
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("this is not a recording")
    r = subprocess.run([sys.executable, "-m", "tvc", "review", str(bogus)], capture_output=True, text=True)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr
    truncated = tmp_path / "truncated.mcap"
    data = files[0].read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    r = subprocess.run([sys.executable, "-m", "tvc", "review", str(truncated), "--json"], capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout)["closed"][str(truncated)] is False


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_a_full_disk_stops_the_recording_not_the_loop(tmp_path, router):
    port, _ = router
    disk = tmp_path / "small"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(disk)], check=True)
    try:
        with Service(tmp_path, port, record_dir=str(disk), record_can=True) as svc:
            start = Mark.of(svc.service.stats)
            recorder = lambda: svc.service.status() and svc.service.status().io.recorder  # noqa: E731
            assert until(lambda: recorder() and recorder().failed, 60.0)
            time.sleep(1.0)  # and the loop after it
            io = recorder()
            assert io.failed and "No space left" in io.failed
            assert_never_held(svc.service.stats, start)
            assert wait_state(svc, "active", 20.0) == "active"
        log = (tmp_path / "tvc.log").read_text()
        assert '"recording_stopped"' in log and '"level": "error"' in log
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_the_queue_drops_its_oldest_and_counts_them():
    from tvc.io.telemetry import BoundedQueue, Item

    q = BoundedQueue(5)
    for k in range(12):
        q.put(Item("state", k, k, {"k": k}))
    assert q.dropped == 7 and [i.payload["k"] for i in q.get_all(0.0)] == [7, 8, 9, 10, 11]
    t0 = time.monotonic()
    assert q.get_all(0.05) == [] and time.monotonic() - t0 >= 0.04  # an empty queue waits, bounded


def read_mcap(path):
    with path.open("rb") as f:
        return [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages()]


@pytest.mark.parametrize("by", ["size", "duration"])
def test_the_recording_rotates_by_size_and_by_duration_and_every_file_is_complete(tmp_path, by):
    from tvc.io.log import EventLog
    from tvc.io.recorder import McapRecorder
    from tvc.io.telemetry import BoundedQueue, Item

    q = BoundedQueue(10_000)
    size, duration = (20_000, 600.0) if by == "size" else (64 * 2**20, 0.4)
    with open(os.devnull, "w") as null:
        rec = McapRecorder(tmp_path, q, EventLog("tvc", null), ("state",), size, duration, flush_s=0.1).start()
        for k in range(600):
            q.put(Item("state", k, time.time_ns(), {"stamp_ns": k, "state": "active", "pad": os.urandom(40).hex()}))
            time.sleep(0.002)
        time.sleep(0.3)
        rec.stop()
    files = sorted(tmp_path.glob("tvc-*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1]))
    assert len(files) >= 3 and rec.counters().files == len(files) and rec.failed is None
    got = [m["stamp_ns"] for f in files for _, m in read_mcap(f)]
    assert got == list(range(600))  # nothing lost or repeated across the rotations, in order
    if by == "size":
        assert all(f.stat().st_size < 3 * 20_000 for f in files[:-1])  # rotated soon after the size is passed
