"""Who may command the thruster (issue 17): the roles router (config/zenoh-router-roles.json5) in its own
process, `tvc run --with-sim` as the driver in another, operator and monitor clients with certificates from
config/zenoh-certs.sh; every test asserts a refusal."""

import itertools
import json
import subprocess
import sys
import time

import pytest
import zenoh

from tests.support.waits import until
from tests.support.zenoh_tls import Router, client_config, configured, make_certs, role_session, role_tls

pytestmark = pytest.mark.skipif(subprocess.run(["which", "openssl"], capture_output=True).returncode != 0, reason="no openssl")


@pytest.fixture(scope="session")
def certs(tmp_path_factory):  # made once per test session, outside the repository
    return make_certs(tmp_path_factory.mktemp("zenoh-certs") / "certs")


def write_toml(path, port, zenoh_config_file, extra=""):
    path.write_text(
        f'{extra}[telemetry]\nzenoh_mode = "client"\nzenoh_connect = ["tls/127.0.0.1:{port}"]\n'
        f'zenoh_config_file = "{zenoh_config_file}"\nrecord = false\n'
    )
    return path


class Vehicle:
    def __init__(self, certs, d):
        self.certs, self.dir = certs, d
        self.router = Router(certs, d)
        port = self.router.port
        driver = write_toml(
            d / "vehicle.toml", port, configured("zenoh-tls-example.json5", certs, port, d), "[mavlink]\nenabled = false\n"
        )
        for role in ("operator", "monitor"):
            write_toml(d / f"{role}.toml", port, configured(f"zenoh-client-{role}.json5", certs, port, d))
        self.driver_config = driver
        self.driver = self._start_driver()
        self.monitor = role_session(certs, port, "monitor")
        assert self.wait(lambda s: s.get("state") == "active", 20.0)["state"] == "active", (d / "tvc.log").read_text()[-2000:]

    def _start_driver(self):
        with (self.dir / "tvc.log").open("a") as log:
            return subprocess.Popen(
                # no script: at neutral, legs mid-stroke (see test_fuzz_zenoh.py: the circle at the reach's edge and a
                # stalled loop can latch out_of_stroke, which would fail every later test here)
                [sys.executable, "-m", "tvc", "run", "--with-sim", "--config", str(self.driver_config)],
                stdout=log,
                stderr=log,
                cwd=self.dir,
            )

    def assert_active(self):
        """Each test starts from an active driver. One that a test left latched (a fault whose action is disable,
        an e-stop not cleared) fails the next test here, with the driver's last faults: it is not restarted."""
        s = self.wait(lambda s: s.get("state") == "active", 20.0)
        log = (self.dir / "tvc.log").read_text().splitlines()
        faults = [ln for ln in log if '"event": "fault"' in ln][-3:]
        assert s.get("state") == "active", f"the driver is {s.get('state')!r} at a test's start; its last faults: {faults}"

    def state(self):
        """The driver's status, as the monitor may query it."""
        got = [r.ok for r in self.monitor.get("auv/tvc/query/state", timeout=2.0) if r.ok is not None]
        return json.loads(got[0].payload.to_string()) if got else {}

    def wait(self, cond, timeout_s):
        deadline = time.monotonic() + timeout_s
        while True:
            s = self.state()
            if cond(s) or time.monotonic() > deadline:
                return s
            time.sleep(0.1)

    def estop_cli(self, role, *args):
        r = subprocess.run(
            [sys.executable, "-m", "tvc", "estop", "--config", str(self.dir / f"{role}.toml"), "--json", *args],
            capture_output=True,
            text=True,
            timeout=30,
        )
        return r

    def close(self):
        self.monitor.close()
        self.driver.terminate()
        try:
            assert self.driver.wait(10) == 0
        finally:
            if self.driver.poll() is None:
                self.driver.kill()
                self.driver.wait()
            self.router.close()


@pytest.fixture(scope="module")
def vehicle_process(certs, tmp_path_factory):
    v = Vehicle(certs, tmp_path_factory.mktemp("vehicle"))
    yield v
    v.close()


@pytest.fixture
def vehicle(vehicle_process):
    vehicle_process.assert_active()
    return vehicle_process


def zenoh_io(state):
    return state["io"]["zenoh"]


def test_a_monitor_receives_state_at_20_hz_and_its_commands_never_reach_the_driver(vehicle):
    m = vehicle.monitor
    got = []  # (arrival, the loop's stamp)
    sub = m.declare_subscriber("auv/tvc/state", lambda s: got.append((time.monotonic(), json.loads(s.payload.to_bytes()))))
    assert until(lambda: len(got) >= 41, 30.0), len(got)
    sub.undeclare()
    stamps_s = [st["stamp_ns"] / 1e9 for _, st in got[1:41]]
    gaps = [b - a for (a, _), (b, _) in itertools.pairwise(got[1:41])]
    rate_hz = (len(stamps_s) - 1) / (stamps_s[-1] - stamps_s[0])
    print(json.dumps({"monitor_state_rate_hz": round(rate_hz, 1), "worst_gap_s": round(max(gaps), 3)}))
    # on the loop's clock (the telemetry hub's schedule, exact in virtual time: tests/unit/test_telemetry_schemas.py);
    # the arrivals in wall time, generously: none held for a second
    assert rate_hz == pytest.approx(20.0, rel=0.25) and max(gaps) < 1.0, (rate_hz, max(gaps))
    for key, payload in (
        ("auv/tvc/cmd/estop", b"estop"),
        ("auv/tvc/cmd/clear", b"clear"),
        ("auv/tvc/cmd/*", b"estop"),
        ("auv/tvc/**", None),
    ):
        assert list(m.get(key, payload=payload, timeout=1.0)) == [], key  # refused at the router: no reply at all
    r = vehicle.estop_cli("monitor", "--timeout-s", "1")
    assert r.returncode == 1 and "no service answered auv/tvc/cmd/estop" in r.stderr, r.stderr
    time.sleep(1.2)  # the driver's counters refresh at least once a second
    s = vehicle.state()
    assert s["state"] == "active"
    assert zenoh_io(s)["commands"] == {} and zenoh_io(s)["commands_refused"] == {}  # nothing reached it
    assert zenoh_io(s)["handler_errors"] == 0


def test_the_operators_estop_latches_a_monitors_clear_does_nothing_the_operators_clear_releases(vehicle):
    r = vehicle.estop_cli("operator")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["replies"] == [{"command": "estop", "accepted": True, "state": "active"}]
    assert vehicle.wait(lambda s: s.get("state") == "estop", 10.0)["state"] == "estop"
    assert list(vehicle.monitor.get("auv/tvc/cmd/clear", payload=b"clear", timeout=1.0)) == []
    r = vehicle.estop_cli("monitor", "--clear", "--timeout-s", "1")
    assert r.returncode == 1 and "no service answered auv/tvc/cmd/clear" in r.stderr
    time.sleep(1.2)
    s = vehicle.state()
    assert s["state"] == "estop"  # latched
    assert zenoh_io(s)["commands"] == {"estop": 1} and zenoh_io(s)["commands_refused"] == {}
    r = vehicle.estop_cli("operator", "--clear")
    assert r.returncode == 0 and json.loads(r.stdout)["replies"][0]["accepted"] is True, r.stderr
    assert vehicle.wait(lambda s: s.get("state") == "active", 20.0)["state"] == "active"
    s = vehicle.wait(lambda s: zenoh_io(s)["commands"].get("clear") == 1, 10.0)
    assert zenoh_io(s)["commands"] == {"estop": 1, "clear": 1} and zenoh_io(s)["commands_refused"] == {}


def test_no_certificate_another_ca_or_plain_tcp_cannot_connect(vehicle, certs):
    port = vehicle.router.port
    refused = {
        "no client certificate": client_config(port, {"root_ca_certificate": str(certs / "ca.pem")}, timeout_ms=1000),
        "an 'operator' certificate from another CA": client_config(port, role_tls(certs, "intruder"), timeout_ms=1000),
        "plain TCP": client_config(port, None, "tcp", timeout_ms=1000),
    }
    for what, conf in refused.items():
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
            pytest.fail(f"{what}: a session opened")
    role_session(certs, port, "operator").close()  # the same router takes a certificate of its CA


def test_a_monitor_can_neither_publish_telemetry_nor_answer_for_the_driver(vehicle, certs):
    """Default deny: a monitor's puts below auv/tvc and its queryables never reach an operator."""
    op = role_session(certs, vehicle.router.port, "operator")
    got = []
    sub = op.declare_subscriber("auv/tvc/state", lambda s: got.append(json.loads(s.payload.to_bytes())))
    fake = [
        vehicle.monitor.declare_queryable(f"auv/tvc/{k}", lambda q: q.reply(q.key_expr, b'{"state": "fake"}'))
        for k in ("query/state", "cmd/estop")
    ]
    time.sleep(0.3)
    for _ in range(20):
        vehicle.monitor.put("auv/tvc/state", b'{"state": "estop"}')
        time.sleep(0.01)
    time.sleep(0.5)
    sub.undeclare()
    replies = [json.loads(r.ok.payload.to_string()) for r in op.get("auv/tvc/query/state", timeout=1.0) if r.ok]
    for q in fake:
        q.undeclare()
    op.close()
    assert got and all("loop" in s for s in got), got[-1]  # only the driver's samples
    assert [r["state"] != "fake" and "loop" in r for r in replies] == [True]  # one reply, the driver's
