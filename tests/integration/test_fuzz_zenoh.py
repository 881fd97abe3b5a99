"""A seeded fuzz of the service's Zenoh side (issue 15.9): `tvc run --with-sim` in its own process, a client on
loopback sending junk payloads (random bytes, huge, empty, JSON garbage, near-miss command names) and wildcards
to every key the service declares (its queryables, its liveliness token; puts and deletes on its published keys,
which it does not subscribe to). Asserted: no handler exception, not one command acted, every command query
refused and counted, the state and the configuration unchanged, state telemetry at 20 Hz throughout, and the
service's memory bounded."""

import itertools
import json
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tests.support.zenoh_tls import client_config, free_tcp_port

SEED = 1517
PREFIX = "auv/tvc"
COMMANDS = ("estop", "clear", "tare")  # cmd/tare exists with the load monitor on (the default)
QUERYABLES = ("query/state", "query/config", *(f"cmd/{c}" for c in COMMANDS))
PUBLISHED = ("state", "events", "setpoints", "legs", "tf", "counters")
WILDCARDS = (
    "**",
    "auv/**",
    "auv/tvc/**",
    "auv/tvc/*",
    "auv/tvc/*/*",
    "auv/tvc/cmd/*",
    "auv/tvc/cmd/**",
    "auv/tvc/query/*",
    "auv/*/cmd/estop",
    "*/tvc/cmd/clear",
    "auv/tvc/cmd/e$*",
    "auv/tvc/cmd/$*ear",
    "auv/tvc/**/clear",
)


def junk_payload(rng: random.Random) -> bytes | None:
    kind = rng.randrange(8)
    if kind == 0:
        return None
    if kind == 1:
        return b""
    if kind == 2:
        return rng.randbytes(rng.randrange(1, 512))
    if kind == 3:
        return rng.randbytes(rng.choice((65_536, 262_144, 1_048_576)))  # huge
    if kind == 4:
        return json.dumps(junk_json(rng, 3)).encode()
    if kind == 5:  # near misses of a command's name
        name = rng.choice(COMMANDS).encode()
        return rng.choice((name.upper(), name + b"\n", b" " + name, name + b"\0", name[:-1], name * 2, b'"' + name + b'"'))
    if kind == 6:
        return rng.choice(COMMANDS).encode()  # the right name: only ever sent to a wildcard or the other command
    return bytes([rng.randrange(256)]) * rng.randrange(1, 4096)


def junk_json(rng: random.Random, depth: int):
    kind = rng.randrange(6 if depth else 4)
    if kind == 0:
        return rng.choice((None, True, False, float("nan"), float("inf"), -1e308, 2**70))
    if kind == 1:
        return rng.uniform(-1e9, 1e9)
    if kind == 2:
        return "".join(chr(rng.randrange(32, 0x2FFF)) for _ in range(rng.randrange(20)))
    if kind == 3:
        return {"command": rng.choice((*COMMANDS, "", "stop", None))}
    if kind == 4:
        return [junk_json(rng, depth - 1) for _ in range(rng.randrange(5))]
    return {str(rng.random()): junk_json(rng, depth - 1) for _ in range(rng.randrange(5))}


def operations(rng: random.Random, n: int):
    """``n`` (verb, key, payload) operations; never a command's exact key with its own name."""
    keys = [f"{PREFIX}/{k}" for k in QUERYABLES] + list(WILDCARDS)
    for _ in range(n):
        verb = rng.choices(("get", "put", "delete", "liveliness"), (70, 15, 5, 10))[0]
        if verb == "get":
            key, payload = rng.choice(keys), junk_payload(rng)
            if payload is not None and key.startswith(f"{PREFIX}/cmd/") and payload == key.rsplit("/", 1)[1].encode():
                payload = payload.upper()
            if rng.random() < 0.1:
                key += "?" + rng.choice(("x=1", "force", "_time=[..]", "estop=true;clear"))
            yield verb, key, payload
        elif verb in ("put", "delete"):
            yield verb, f"{PREFIX}/{rng.choice(PUBLISHED + QUERYABLES + ('alive',))}", junk_payload(rng) or b""
        else:
            yield verb, rng.choice((f"{PREFIX}/alive", *WILDCARDS)), None


def expected_refusals(key: str) -> int:
    """How many command queryables a get on ``key`` reaches (each must refuse it)."""
    ke = zenoh.KeyExpr(key.split("?", 1)[0])
    return sum(ke.intersects(zenoh.KeyExpr(f"{PREFIX}/cmd/{c}")) for c in COMMANDS)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.fixture
def service(tmp_path):
    port = free_tcp_port()
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text(
        f'[mavlink]\nenabled = false\n[telemetry]\nzenoh_mode = "peer"\nzenoh_listen = ["tcp/127.0.0.1:{port}"]\nrecord = false\n'
    )
    with (tmp_path / "tvc.log").open("w") as log:
        proc = subprocess.Popen(
            # no script: the thruster at neutral, its legs mid-stroke. (Flying the circle at the reach's edge, a loop
            # stalled by the host's load overshoots a leg past its stroke end now and then: out_of_stroke, disabled,
            # and latched; that is the stalls' limit, docs/model-in-the-loop.md "Stalls", not the Zenoh input's)
            [sys.executable, "-m", "tvc", "run", "--with-sim", "--config", str(vehicle)],
            stdout=log,
            stderr=log,
            cwd=tmp_path,
        )
    try:
        deadline = time.monotonic() + 60.0
        session = None
        while session is None:
            try:
                session = zenoh.open(client_config(port, None, "tcp", timeout_ms=500))
            except zenoh.ZError:
                assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / "tvc.log").read_text()[-2000:]
                time.sleep(0.2)
        yield proc, session
        session.close()
        proc.terminate()
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def query_json(session, key):
    got = [r.ok for r in session.get(key, timeout=3.0) if r.ok is not None]
    assert len(got) == 1, key
    return json.loads(got[0].payload.to_string())


def fuzz(session, ops) -> tuple[int, int, dict[str, int]]:
    """Run ``ops``; the number of command refusals they must cause, and what was sent, by verb."""
    refusals, sent = 0, {"get": 0, "put": 0, "delete": 0, "liveliness": 0}
    for verb, key, payload in ops:
        sent[verb] += 1
        if verb == "get":
            refusals += expected_refusals(key)
            for reply in session.get(key, payload=payload, timeout=3.0):
                if reply.ok is not None and reply.ok.key_expr is not None:
                    assert not str(reply.ok.key_expr).startswith(f"{PREFIX}/cmd/"), (key, payload)  # never accepted
        elif verb == "put":
            session.put(key, payload)
        elif verb == "delete":
            session.delete(key)
        else:
            list(session.liveliness().get(key, timeout=2.0))
    return refusals, sum(sent.values()), sent


def test_zenoh_fuzz_junk_and_wildcards_on_every_key_act_on_nothing_and_cost_nothing(service, tmp_path):
    proc, session = service
    deadline = time.monotonic() + 60.0
    while query_json(session, f"{PREFIX}/query/state").get("state") != "active":
        assert time.monotonic() < deadline
        time.sleep(0.2)
    config_before = query_json(session, f"{PREFIX}/query/config")
    stamps, states = [], set()
    lock = threading.Lock()

    def on_state(sample):  # the fuzzer's own junk puts on this key arrive here too: only the service's count
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(status, dict) and "loop" in status:
            with lock:
                stamps.append((time.monotonic(), status["stamp_ns"] / 1e9))
                states.add(status.get("state"))

    sub = session.declare_subscriber(f"{PREFIX}/state", on_state)
    rng = random.Random(SEED)
    ops = operations(rng, 2400)
    t0 = time.monotonic()
    want_1, n_1, _ = fuzz(session, itertools.islice(ops, 800))  # warm-up: the allocator's arenas, Zenoh's buffers
    time.sleep(0.5)
    rss_1 = rss_kb(proc.pid)
    want_2, n_2, sent = fuzz(session, ops)
    time.sleep(0.5)
    rss_2 = rss_kb(proc.pid)
    t1 = time.monotonic()
    sub.undeclare()
    time.sleep(1.2)  # the service's counters refresh at least once a second
    state = query_json(session, f"{PREFIX}/query/state")
    zen = state["io"]["zenoh"]
    with lock:
        window = [(t, stamp) for t, stamp in stamps if t0 + 0.2 <= t <= t1]
    gaps = [b - a for (a, _), (b, _) in itertools.pairwise(window)]
    rate_hz = (len(window) - 1) / (window[-1][1] - window[0][1])  # on the loop's clock
    report = {
        "ops": n_1 + n_2,
        "sent": sent,
        "duration_s": round(t1 - t0, 2),
        "refused": zen["commands_refused"],
        "state_rate_hz": round(rate_hz, 1),
        "worst_gap_s": round(max(gaps), 3),
        "rss_kb": [rss_1, rss_2],
    }
    print(json.dumps(report))
    assert zen["handler_errors"] == 0, report
    assert zen["commands"] == {}, report  # not one command acted
    assert sum(zen["commands_refused"].values()) == want_1 + want_2 > 200, report  # each refused and counted
    assert state["rejected"]["zenoh"] == {f"command_{k}": v for k, v in zen["commands_refused"].items()}
    # never e-stopped (so never released either); the service active at the end. (The state may leave active for
    # what no command does: the simulator in the service's process starved by the host, its legs silent for 100 ms
    # and the hold that follows; the service comes back from it.)
    logged = [json.loads(ln) for ln in (tmp_path / "tvc.log").read_text().splitlines() if ln.startswith("{")]
    changes = [e["state"] for e in logged if e.get("event") == "state"]
    assert "estop" not in changes and "estop" not in states, (changes, report)
    deadline = time.monotonic() + 30.0
    while query_json(session, f"{PREFIX}/query/state").get("state") != "active" and time.monotonic() < deadline:
        time.sleep(0.2)
    assert query_json(session, f"{PREFIX}/query/state")["state"] == "active", changes
    assert query_json(session, f"{PREFIX}/query/config") == config_before
    # state telemetry throughout: 20 Hz on the loop's clock (1 % in virtual time, tests/unit/test_telemetry_schemas.py),
    # and in wall time never held for a second
    assert rate_hz == pytest.approx(20.0, rel=0.2) and max(gaps) < 1.0, report
    assert rss_2 - rss_1 < 8 * 1024, report  # 1,600 more operations (megabyte payloads among them) leave < 8 MB
