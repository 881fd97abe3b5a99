"""Zenoh commands act only on their exact key with their name as payload (issue 15.1): real sessions on loopback."""

import contextlib
import json
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from tests.support.response import mismatch
from tests.support.rig import RunningService
from tests.support.waits import until
from tests.support.zenoh_tls import client_config, free_tcp_port


class Service(RunningService):
    """The service with simulated actuators, a Zenoh peer listening on ``port`` (no router needed)."""

    def __init__(self, tmp_path, port, **overrides):
        self.port = port
        tel = {"zenoh_mode": "peer", "zenoh_listen": [f"tcp/127.0.0.1:{port}"], "record": False}
        super().__init__(tmp_path, {"telemetry": tel, "mavlink": {"enabled": False}, **overrides})


def wait_state(svc, state, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and svc.service.core.state.value != state:
        time.sleep(0.02)
    return svc.service.core.state.value


def ticks_pass(svc, ticks=20, timeout_s=20.0):
    """Until the loop has ticked ``ticks`` times more: a request taken at the next tick has acted by then."""
    stats = svc.service.stats
    start = stats.ticks
    assert until(lambda: stats.ticks >= start + ticks, timeout_s), "the loop did not tick"


def replies(session, key, payload=None):
    out = []
    for r in session.get(key, payload=payload, timeout=2.0):
        if r.ok is not None:
            out.append(("ok", str(r.ok.key_expr), json.loads(r.ok.payload.to_string())))
        else:
            out.append(("err", None, json.loads(r.err.payload.to_string())))
    return sorted(out, key=lambda r: (r[0], r[1] or "", json.dumps(r[2], sort_keys=True)))


@contextlib.contextmanager
def service_and_session(tmp_path, **overrides):
    port = free_tcp_port()
    with Service(tmp_path, port, **overrides) as svc:
        assert wait_state(svc, "active", 20.0) == "active"
        session = None
        deadline = time.monotonic() + 5.0
        while session is None:
            try:
                session = zenoh.open(client_config(port, None, "tcp"))
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        try:
            yield svc, session
        finally:
            session.close()


@pytest.fixture
def running(tmp_path):
    """The service without the load monitor (on by default since issue 25): no cmd/tare."""
    with service_and_session(tmp_path, control={"load_monitor": False}) as both:
        yield both


def test_a_wildcard_get_never_releases_a_latched_estop(running):
    svc, session = running
    zen = svc.built.zenoh
    assert zen is not None
    assert [r[0] for r in replies(session, "auv/tvc/cmd/estop", b"estop")] == ["ok"]
    assert wait_state(svc, "estop", 10.0) == "estop"
    browsed = replies(session, "auv/tvc/**")  # a monitoring tool browsing the key space
    ticks_pass(svc)  # a clear would release at the next tick
    assert svc.service.core.state.value == "estop"  # e76c776: cmd/estop and cmd/clear both acted, estop -> active
    assert [r[1] for r in browsed if r[0] == "ok"] == ["auv/tvc/query/config", "auv/tvc/query/schemas", "auv/tvc/query/state"]
    assert sorted(r[2]["command"] for r in browsed if r[0] == "err") == ["clear", "estop"]  # no tare: no load monitor
    assert {r[2]["reason"] for r in browsed if r[0] == "err"} == {"wildcard"}
    # the right payload on a wildcard key acts neither
    assert [r[2]["reason"] for r in replies(session, "auv/tvc/cmd/*", b"clear")] == ["wildcard", "wildcard"]
    assert [r[2]["reason"] for r in replies(session, "auv/tvc/cmd/**", b"clear")] == ["wildcard", "wildcard"]
    assert [r[2]["reason"] for r in replies(session, "auv/tvc/cmd/cl$*", b"clear")] == ["wildcard"]
    ticks_pass(svc)
    assert svc.service.core.state.value == "estop"
    assert zen.accepted == {"estop": 1} and zen.refused == {"wildcard": 7}
    status = svc.service.status()
    assert status is not None and status.rejected is not None
    assert dict(status.rejected.zenoh or {}) == {"command_wildcard": 7}
    assert [r[0] for r in replies(session, "auv/tvc/cmd/clear", b"clear")] == ["ok"]
    assert wait_state(svc, "active", 20.0) == "active"
    assert zen.accepted == {"estop": 1, "clear": 1} and zen.handler_errors == 0


NEAR_MISSES = [(None, "no_payload"), (b"", "wrong_payload"), (b"clear", "wrong_payload"), (b"ESTOP", "wrong_payload")]
NEAR_MISSES += [(b"estop\n", "wrong_payload"), (b" estop", "wrong_payload"), (b'{"command": "estop"}', "wrong_payload")]


def test_a_command_acts_only_with_its_name_as_payload(running):
    svc, session = running
    zen = svc.built.zenoh
    assert zen is not None
    for payload, reason in NEAR_MISSES:
        got = replies(session, "auv/tvc/cmd/estop", payload)
        assert got == [("err", None, {"command": "estop", "accepted": False, "reason": reason})], payload
    ticks_pass(svc)  # an e-stop would act at the next tick
    assert svc.service.core.state.value != "estop" and zen.accepted == {}
    assert zen.refused == {"no_payload": 1, "wrong_payload": len(NEAR_MISSES) - 1}
    assert replies(session, "auv/tvc/cmd/estop", b"estop")[0][2] == {"command": "estop", "accepted": True, "state": "active"}
    assert wait_state(svc, "estop", 10.0) == "estop"
    for payload in (None, b"", b"estop", b"CLEAR", b"clear\n", b" clear", b'{"command": "clear"}'):
        got = replies(session, "auv/tvc/cmd/clear", payload)  # the clear likewise: nothing but b"clear" clears
        assert [(r[0], r[2]["accepted"]) for r in got] == [("err", False)], payload
    ticks_pass(svc)
    assert svc.service.core.state.value == "estop" and zen.accepted == {"estop": 1}
    assert sum(zen.refused.values()) == 2 * len(NEAR_MISSES) and zen.handler_errors == 0


def test_tvc_tare_zeros_the_load_readings_of_a_plant_off_the_model(tmp_path):
    """`tvc tare` at rest with the propeller stopped (the plant 20 % heavier, a sensor bias): the thrust read goes
    from about 25 N to within 3 N of 0, and the log says what was zeroed."""
    overrides = {"control": {"load_monitor": True}, "platform": {"thrust_n": 0.0}, "sim": mismatch(1.0)}
    with service_and_session(tmp_path, **overrides) as (svc, session):
        assert [r[0] for r in replies(session, "auv/tvc/cmd/estop", b"estop")] == ["ok"]
        assert wait_state(svc, "estop", 10.0) == "estop"
        assert [r[0] for r in replies(session, "auv/tvc/cmd/tare", b"tare")] == ["ok"]  # asked while e-stopped: refused
        assert until(lambda: "tare_refused" in (tmp_path / "tvc.log").read_text(), 10.0)  # at the loop's next tick
        assert [r[0] for r in replies(session, "auv/tvc/cmd/clear", b"clear")] == ["ok"]
        assert wait_state(svc, "active", 20.0) == "active"
        records = []
        svc.service.load_sinks.append(lambda record, now_ns: records.append(record))
        assert until(lambda: len(records) >= 30, 30.0), len(records)  # the first ten after the start-up left out
        before = [r.thrust_n for r in records[-20:]]
        cli = [sys.executable, "-m", "tvc", "tare", "--zenoh-connect", f"tcp/127.0.0.1:{svc.port}", "--json"]
        r = subprocess.run(cli, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["replies"] == [{"command": "tare", "accepted": True, "state": "active"}]
        assert until(lambda: "tare_done" in (tmp_path / "tvc.log").read_text(), 30.0, poll_s=0.05)
        n = len(records)
        assert until(lambda: len(records) >= n + 20, 30.0), len(records) - n
        after = [r.thrust_n for r in records[n:]]
    events = [json.loads(ln) for ln in (tmp_path / "tvc.log").read_text().splitlines()]
    done = [e for e in events if e["event"] == "tare_done"]
    tare_events = [e["event"] for e in events if e["event"].startswith("tare_")]
    assert tare_events == ["tare_requested", "tare_refused", "tare_requested", "tare_started", "tare_done"]
    assert [e["reason"] for e in events if e["event"] == "tare_refused"] == ["the service is estop, not active"]
    assert len(after) >= 20
    assert abs(np.mean(before)) > 10.0 and abs(np.mean(after)) < 3.0, (np.mean(before), np.mean(after))
    assert done[0]["thrust_before_n"] == pytest.approx(np.mean(before), abs=3.0)
    assert svc.built.zenoh is not None and svc.built.zenoh.accepted == {"estop": 1, "tare": 2, "clear": 1}


def test_tvc_tare_without_the_load_monitor_finds_no_service_and_says_why(running):
    svc, _ = running
    cli = [sys.executable, "-m", "tvc", "tare", "--zenoh-connect", f"tcp/127.0.0.1:{svc.port}", "--timeout-s", "1"]
    r = subprocess.run(cli, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "only with control.load_monitor on" in r.stderr, r.stderr
