"""The live view (``tvc run --foxglove``) against an independent client of the Foxglove WebSocket protocol.

The service runs as a process; tests/js/live_client.mjs (@foxglove/ws-protocol's FoxgloveClient over `ws`)
reads the channel list, the schemas and the messages; a client that subscribes and never reads again
must not grow the service's memory nor make the loop late; a slow client's backlog is bounded and its
drops are counted.
"""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import pytest

from tests.support.loop_health import assert_ticked
from tests.support.node import NodeChecks
from tests.support.waits import until
from tvc.io.log import EventLog
from tvc.io.telemetry import TOPICS, BoundedQueue, Item, channel_topic

STATE_RATE_HZ = 20.0
WATCH_S = 4.0
SLOW_S = 7.0
BASELINE_S = 3.0


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def tree_rss_kb(pid: int) -> int:
    """The process and its children (the live view's server process)."""
    children = [int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()]
    return rss_kb(pid) + sum(tree_rss_kb(c) for c in children)


class LiveService:
    """``tvc run --with-sim --script circle --foxglove 127.0.0.1:0`` as a process; ``url`` from its event log."""

    def __init__(self, tmp: Path, **telemetry) -> None:
        tel = {"record_can": True, "zenoh_enabled": False, **telemetry}
        conf = tmp / "live.toml"
        conf.write_text(
            "[telemetry]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in tel.items()) + "[mavlink]\nenabled = false\n"
        )
        self.record_dir = tmp / "rec"
        cmd = [sys.executable, "-m", "tvc", "run", "--config", str(conf), "--with-sim", "--script", "circle"]
        cmd += ["--foxglove", "127.0.0.1:0", "--record-dir", str(self.record_dir)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp)
        self.events: list[dict] = []
        self._url = threading.Event()
        self.url = ""
        self._reader = threading.Thread(target=self._read_log, daemon=True)
        self._reader.start()
        assert self._url.wait(20), f"no foxglove_server event: {self.events[-5:]}"

    def _read_log(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            self.events.append(ev)
            if ev.get("event") == "foxglove_server":
                self.url = ev["url"]
                self._url.set()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(15)
        self._reader.join(5)
        assert self.proc.stderr is not None
        self.proc.stderr.close()
        return rc


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One live service for the module's two client tests: the one that never reads first, then the watching
    client's, which stops it (its recording is read closed)."""
    svc = LiveService(tmp_path_factory.mktemp("live"))
    yield svc
    svc.stop()


def test_a_client_that_never_reads_neither_grows_memory_nor_slows_the_loop(live, node_checks: NodeChecks):
    assert until(lambda: any(e.get("event") == "state" and e.get("state") == "active" for e in live.events), 60.0)
    slow = node_checks.popen("live_client.mjs", "slow", live.url, str(SLOW_S), str(BASELINE_S))
    rss = []
    while slow.poll() is None:
        rss.append(tree_rss_kb(live.proc.pid))
        time.sleep(0.5)
    stdout, stderr = slow.communicate()
    assert slow.returncode == 0, stderr
    out = json.loads(stdout)
    samples = out["samples"]
    base = [s for s in samples if not s["slow"]]
    during = [s for s in samples if s["slow"]]
    assert out["slowSubscribed"] == len(TOPICS) and len(base) >= BASELINE_S - 1 and len(during) >= SLOW_S - 1
    rss_before = rss[int(BASELINE_S / 0.5) - 1]  # just before the slow client connected
    first, last = base[-1], during[-1]
    span_s = last["t_s"] - first["t_s"]
    # the loop was never held by the client: held, it would tick not at all for the client's seconds
    assert_ticked(last["ticks"] - first["ticks"], span_s, 200.0)
    late_base = (base[-1]["late_ticks"] - base[0]["late_ticks"]) / (base[-1]["t_s"] - base[0]["t_s"]) * span_s
    late_slow = last["late_ticks"] - first["late_ticks"]
    fox = last["foxglove"]
    growth_mb = (max(rss) - rss_before) / 1024
    print(
        f"[report] client that never reads, {span_s:.0f} s: {fox['logged'] - first['foxglove']['logged']} messages logged, "
        f"RSS growth {growth_mb:.1f} MB, late ticks {late_slow} (at the rate without it: {late_base:.1f})"
    )
    # the late ticks with and without the client are the host's figures (a CI host made a third of them late
    # with no client at all): `tests/bench/run.py --live` measures the p99 period with two clients against none
    assert fox["clients"] == 2 and fox["subscriptions"] == len(TOPICS) + 1
    assert fox["dropped"] == 0 and fox["errors"] == 0 and last["dropped"]["foxglove"] == 0
    assert growth_mb < 16


def test_live_view_channels_schemas_and_rates_seen_by_an_independent_client(live, node_checks: NodeChecks):
    out = node_checks.run("live_client.mjs", "watch", live.url, str(WATCH_S), "2.0")
    assert live.stop() == 0
    assert out["error"] is None and out["serverInfo"]["name"] == "tvc"
    channels = out["channels"]
    assert set(channels) == {channel_topic(t) for t in TOPICS}  # every topic, /tvc/can included (record_can)
    for topic, ch in channels.items():
        name, schema = TOPICS[{channel_topic(k): k for k in TOPICS}[topic]]
        assert (ch["schemaName"], ch["schemaEncoding"], ch["encoding"]) == (name, "jsonschema", "json")
        assert ch["schema"] == schema  # the recording's schema, byte for byte as JSON
    assert {t: (c["invalid"], c["officialInvalid"], c["errors"]) for t, c in channels.items()} == {
        t: (0, 0, []) for t in channels
    }
    assert channels["/tf"]["official"] == "foxglove.FrameTransform"
    # on the loop's clock (the messages' log times): 20 Hz configured, within a generous 20 % (a stall of the loop
    # restarts the hub's schedule; 1 % in virtual time, tests/unit/test_telemetry_schemas.py)
    rates = {t: c["logTimeRateHz"] for t, c in channels.items()}
    for topic in ("/tvc/state", "/tvc/legs", "/tf"):
        assert rates[topic] == pytest.approx(STATE_RATE_HZ, rel=0.2), rates
    # the script's thread plays at 50 Hz at most: each setpoint once, none made up
    assert 0 < rates["/tvc/setpoints"] <= 50.0 * 1.10
    # every frame sent and received, 4-5 a tick against the state's one every 10 ticks of a loop on time
    assert channels["/tvc/can"]["received"] > 2 * channels["/tvc/state"]["received"]
    # nothing lost or added on the way: the client got exactly what the recorder wrote in the same window
    from mcap.reader import make_reader

    (path,) = sorted(live.record_dir.glob("*.mcap"))
    with path.open("rb") as f:
        recorded = [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages()]
    for topic in ("/tvc/state", "/tf", "/tvc/setpoints"):
        ch = channels[topic]
        first, last = int(ch["firstLogTime"]), int(ch["lastLogTime"])
        window = [t for tp, t in recorded if tp == topic and first <= t <= last]
        assert len(window) == ch["received"], topic
    state = out["lastState"]
    assert state["io"]["foxglove"]["clients"] == 1 and state["io"]["foxglove"]["subscriptions"] == len(TOPICS)
    assert state["io"]["foxglove"]["dropped"] == 0 and state["io"]["foxglove"]["errors"] == 0


def _slow_raw_client(port: int) -> socket.socket:
    """The WebSocket handshake and a subscription to every channel, by hand; then this socket is never read."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"advertise" not in head:
        head += s.recv(65536)
    assert head.startswith(b"HTTP/1.1 101"), head[:200]
    body = json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i + 1} for i in range(len(TOPICS))]}).encode()
    mask = os.urandom(4)
    header = bytes([0x81, 0xFE]) + len(body).to_bytes(2, "big") + mask  # a masked text frame, 16-bit length
    s.sendall(header + bytes(b ^ mask[i % 4] for i, b in enumerate(body)))
    return s


def test_a_slow_clients_backlog_is_bounded_and_its_drops_are_counted():
    """Far more than a socket buffer holds (about 100 MB) to a client that reads nothing: the SDK's outbox
    overflows (counted), neither this process nor the server's grows with it, and nothing blocks."""
    from tvc.io.foxglove_ws import FoxgloveServer

    queue = BoundedQueue(100)
    server = FoxgloveServer("127.0.0.1:0", queue, EventLog("test", io.StringIO()), backlog=64).start()
    try:
        client = _slow_raw_client(server.port)
        deadline = time.monotonic() + 5
        while asdict(server.snapshot())["subscriptions"] < len(TOPICS) and time.monotonic() < deadline:
            time.sleep(0.01)
        rss_before, child_before = rss_kb(os.getpid()), rss_kb(server.pid)
        payload = {"stamp_ns": 0, "state": "active", "padding": "x" * 16_000}
        n, t0 = 6000, time.monotonic()
        for i in range(n):
            queue.put(Item("state", i, time.time_ns(), payload))
            # paced by the pipe, as the hub's drops and the pipe's are not what this tests (a loaded machine
            # drains more slowly); the SDK's outbox for the client still overflows many times over
            while i % 20 == 0 and (lambda c: i - c["sent"] + c["pending_bytes"] / 16_000)(asdict(server.snapshot())) > 40:
                time.sleep(0.001)
        while (lambda c: c["logged"] + c["dropped"] + c["pipe_dropped"])(
            asdict(server.snapshot())
        ) < n and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        took_s = time.monotonic() - t0
        growth_mb = (rss_kb(os.getpid()) - rss_before) / 1024
        child_growth_mb = (rss_kb(server.pid) - child_before) / 1024
        snap = asdict(server.snapshot())
        client.close()
    finally:
        server.stop()
    sent_mb = n * 16_000 / 2**20
    print(
        f"[report] slow raw client: {sent_mb:.0f} MB logged in {took_s:.1f} s, RSS growth {growth_mb:.1f} MB here, "
        f"{child_growth_mb:.1f} MB in the server process, {snap}"
    )
    assert snap["sent"] + snap["dropped"] + snap["pipe_dropped"] == n and snap["logged"] == snap["sent"] == n
    assert snap["outbox_full"] >= 1  # the SDK reported the full outbox (and dropped for that client only)
    assert growth_mb < 0.25 * sent_mb and child_growth_mb < 0.25 * sent_mb


@pytest.mark.parametrize(
    ("address", "status", "message"),
    [
        ("nonsense", 2, "telemetry.foxglove: 'nonsense' is not HOST:PORT, e.g. 127.0.0.1:8765"),
        ("127.0.0.1:70000", 2, "telemetry.foxglove: '127.0.0.1:70000' is not HOST:PORT"),
        ("in-use", 1, "Address already in use"),
    ],
)
def test_a_bad_or_busy_address_is_a_clear_error(tmp_path, address, status, message):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        if address == "in-use":
            address = f"127.0.0.1:{busy.getsockname()[1]}"
        r = subprocess.run(
            [sys.executable, "-m", "tvc", "run", "--with-sim", "--no-mavlink", "--foxglove", address, "--duration-s", "1"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
    assert r.returncode == status and message in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_the_server_process_survives_any_input_line_and_counts_the_bad_ones():
    """Seeded fuzz of the pipe's line format: valid lines are logged, any other line is counted and skipped."""
    import random

    rng = random.Random(13)
    lines, valid = [], 0
    for i in range(600):
        if i % 3 == 0:
            lines.append(b'state %d {"stamp_ns":%d}' % (time.time_ns(), i))
            valid += 1
        else:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60))).replace(b"\n", b"")
            lines.append(rng.choice([b"", b"state ", b"tf x ", b"nosuch 1 "]) + junk)
    expected_bad = 0
    for line in lines[1::3] + lines[2::3]:
        parts = line.split(b" ", 2)
        try:
            ok = len(parts) == 3 and parts[0].decode() in TOPICS and int(parts[1]) is not None
        except (ValueError, UnicodeDecodeError):
            ok = False
        valid += ok
        expected_bad += not ok
    proc = subprocess.Popen(
        [sys.executable, "-m", "tvc.io.foxglove_ws", "--host", "127.0.0.1", "--port", "0"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    assert proc.stdin is not None and proc.stdout is not None
    assert json.loads(proc.stdout.readline())["port"] > 0
    proc.stdin.write(b"\n".join(lines) + b"\n")
    proc.stdin.flush()
    deadline = time.monotonic() + 10
    report = {}
    while time.monotonic() < deadline and report.get("logged", 0) + report.get("errors", 0) < len(lines):
        report = json.loads(proc.stdout.readline())
    alive = proc.poll() is None
    proc.stdin.close()
    assert proc.wait(10) == 0
    proc.stdout.close()
    assert alive and report["logged"] == valid and report["errors"] == expected_bad == len(lines) - valid


def test_a_stalled_server_process_costs_the_service_nothing_but_counted_drops():
    """The server process stopped (SIGSTOP): the pipe and what waits for it fill to their bound, the rest is
    dropped and counted, and nothing in this process waits or grows; SIGCONT and it serves again."""
    from tvc.io.foxglove_ws import PIPE_BYTES, FoxgloveServer

    queue = BoundedQueue(100)
    server = FoxgloveServer("127.0.0.1:0", queue, EventLog("test", io.StringIO())).start()
    assert server.pid is not None
    payload = {"stamp_ns": 0, "state": "active", "padding": "x" * 16_000}
    n = 3000
    try:
        os.kill(server.pid, signal.SIGSTOP)
        rss_before = rss_kb(os.getpid())
        t0 = time.monotonic()
        for i in range(n):
            queue.put(Item("state", i, time.time_ns(), payload))
            if i % 50 == 0:
                time.sleep(0.002)  # the hub queue's drops are not what this tests
        put_s = time.monotonic() - t0
        deadline = time.monotonic() + 10
        while (lambda c: c["sent"] + c["dropped"] + c["pipe_dropped"])(
            asdict(server.snapshot())
        ) < n and time.monotonic() < deadline:
            time.sleep(0.02)
        stalled = asdict(server.snapshot())
        growth_mb = (rss_kb(os.getpid()) - rss_before) / 1024
        os.kill(server.pid, signal.SIGCONT)
        deadline = time.monotonic() + 10
        while asdict(server.snapshot())["logged"] < stalled["sent"] and time.monotonic() < deadline:
            time.sleep(0.05)
        queue.put(Item("state", n, time.time_ns(), payload))  # the pipe drained: this one goes through
        while asdict(server.snapshot())["logged"] < stalled["sent"] + 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        resumed = asdict(server.snapshot())
    finally:
        os.kill(server.pid, signal.SIGCONT)
        server.stop()
    print(f"[report] stalled server: {n} messages put in {put_s:.2f} s, {stalled}, RSS growth {growth_mb:.1f} MB")
    assert stalled["sent"] + stalled["dropped"] + stalled["pipe_dropped"] == n and stalled["pipe_dropped"] > n / 2
    assert stalled["sent"] * 16_000 < 2.5 * PIPE_BYTES and stalled["pending_bytes"] <= PIPE_BYTES + 17_000
    assert growth_mb < 8 and put_s < 5
    assert resumed["logged"] == stalled["sent"] + 1 and resumed["running"]
