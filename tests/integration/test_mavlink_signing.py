"""MAVLink signing on the vehicle (issue 17.4): with ``signing_required``, a signed autopilot steers while
unsigned, wrongly signed and replayed (stale) setpoints, parameter sets and flight terminations, written into
the very same UDP link and claiming the autopilot's own system and component, are refused, counted and never
act, over a run with both kinds interleaved."""

import json
import math
import random
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_mavlink import Autopilot, Device, attitude, discover, of
from tests.support import ROOT
from tvc.mechanism.spatial import quaternion_from_euler

KEY = bytes(range(32))
FORGED = 300  # forged frames interleaved with the autopilot's own
NAN = math.nan
MAVLINK_EPOCH_S = 1420070400  # signing timestamps: 10 µs units since 2015-01-01


def encoder(key: bytes | None = None, timestamp: int | None = None) -> mav.MAVLink:
    """A MAVLink 2 encoder (no I/O) claiming the autopilot's 1/1; signed with ``key`` if given."""
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = 0
        enc.signing.timestamp = timestamp if timestamp is not None else int((time.time() - MAVLINK_EPOCH_S) * 1e5)
    return enc


def forged_messages(enc: mav.MAVLink) -> dict[str, object]:
    """What a forger would send: a setpoint far from the autopilot's, a gain change, e-stop and clear."""
    q = list(quaternion_from_euler(0.0, math.radians(-10.0), math.radians(6.0)))
    return {
        "setpoint": lambda: enc.gimbal_device_set_attitude_encode(1, 154, 0, q, NAN, NAN, NAN),
        "param_set": lambda: enc.param_set_encode(1, 154, b"TVC_KP", 1.0, mav.MAV_PARAM_TYPE_REAL32),
        "terminate": lambda: enc.command_long_encode(1, 154, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, 0, 0, 0, 0, 0, 0),
        "terminate_clear": lambda: enc.command_long_encode(1, 154, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 0.0, 0, 0, 0, 0, 0, 0),
    }


def test_a_signed_autopilot_steers_while_unsigned_wrongly_signed_and_replayed_frames_on_its_link_never_act(tmp_path):
    (tmp_path / "key.hex").write_text(KEY.hex())
    with Device(tmp_path, signing_key_file=str(tmp_path / "key.hex"), signing_required=True) as d:
        ap = Autopilot(d.port, key=KEY)
        discover(ap)
        ap.settle([], lambda: ap.set_attitude(8.0, 0.0), 8.0, 0.0, 0.3)  # settled on the signed setpoint
        params_before = {name: d.service.params.get(name) for name in d.service.params.names()}
        gimbal = d.built.mavlink
        before = gimbal.snapshot_counters()
        past = int(ap.c.mav.signing.timestamp) - 200_000  # 2 s ago: a captured frame replayed later
        forgers = {"unsigned": encoder(), "wrong_key": encoder(bytes(32)), "replayed": encoder(KEY, timestamp=past)}
        builders = {kind: forged_messages(enc) for kind, enc in forgers.items()}
        rng = random.Random(1704)
        sent: dict[str, int] = {}
        states: set[str] = set()

        def interleaved() -> None:
            ap.set_attitude(8.0, 0.0)  # signed
            kind = rng.choice(list(forgers))
            what = rng.choice(list(builders[kind]))
            ap.c.write(builders[kind][what]().pack(forgers[kind]))  # one datagram, from the autopilot's own socket
            sent[f"{kind}/{what}"] = sent.get(f"{kind}/{what}", 0) + 1
            states.add(d.service.core.state.value)

        msgs = ap.collect_until(lambda _: sum(sent.values()) >= FORGED, 120.0, every=interleaved, period=0.01)
        forged = sum(sent.values())
        handled = lambda: gimbal.snapshot_counters().get("bad_signature", 0) - before.get("bad_signature", 0) >= forged  # noqa: E731
        msgs += ap.collect_until(lambda _: handled(), 10.0, every=lambda: ap.set_attitude(8.0, 0.0), period=0.02)
        after = gimbal.snapshot_counters()
        status = of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")
        pitches = [attitude(m)[0] for m in status]
        yaws = [attitude(m)[1] for m in status]
        beats = [m.system_status for m in of(msgs, "HEARTBEAT") if m.get_srcComponent() == 154]
        refused = after.get("bad_signature", 0) - before.get("bad_signature", 0)
        report = {
            "sent": dict(sorted(sent.items())),
            "forged": forged,
            "refused_bad_signature": refused,
            "signing_rejected": after["signing_rejected"] - before["signing_rejected"],
            "signed_ok": after["signed_ok"] - before["signed_ok"],
            "pitch_deg": [round(min(pitches), 2), round(max(pitches), 2)],
            "yaw_deg": [round(min(yaws), 2), round(max(yaws), 2)],
            "states": sorted(states),
        }
        print(json.dumps(report))
        assert forged >= FORGED and all(n > 10 for n in sent.values()) and len(sent) == 12, report
        assert refused == forged and report["signing_rejected"] == forged, report  # each refused, counted once
        assert report["signed_ok"] >= forged, report  # the autopilot's own frames all along
        assert len(status) >= 3 and all(p == pytest.approx(8.0, abs=0.6) for p in pitches), report  # tilt never moved
        assert all(abs(y) < 0.6 for y in yaws), report
        assert "estop" not in states and mav.MAV_STATE_EMERGENCY not in beats, report  # never e-stopped
        assert {name: d.service.params.get(name) for name in d.service.params.names()} == params_before
        assert d.service.params.get("TVC_KP") == 3.0
        for key in ("param_refused", "rejected_unsigned", "internal_errors"):
            assert after.get(key, 0) == before.get(key, 0), (key, report)  # none reached a handler
        # the same link, signed, does act: a gain change, an e-stop that latches, and its clear
        ap.c.mav.param_set_send(1, 154, b"TVC_KP", 2.5, mav.MAV_PARAM_TYPE_REAL32)
        ap.c.mav.command_long_send(1, 154, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, 0, 0, 0, 0, 0, 0)
        acted = lambda _: d.service.core.state.value == "estop" and d.service.params.get("TVC_KP") == 2.5  # noqa: E731
        ap.collect_until(acted, 10.0, every=lambda: ap.set_attitude(8.0, 0.0))
        assert d.service.core.state.value == "estop" and d.service.params.get("TVC_KP") == 2.5
        ap.c.mav.command_long_send(1, 154, mav.MAV_CMD_DO_FLIGHTTERMINATION, 0, 0.0, 0, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 20.0
        while d.service.core.state.value != "active" and time.monotonic() < deadline:
            ap.collect(0.1, every=lambda: ap.set_attitude(8.0, 0.0))
        assert d.service.core.state.value == "active"
        ap.close()


def test_the_vehicle_drop_in_hands_the_service_its_keys_as_credentials():
    """The deployment the docs describe hangs together: each key the configuration reads from the service's
    credentials directory is one the drop-in loads (docs/security.md)."""
    dropin = (ROOT / "config" / "systemd" / "tvc.service.d" / "vehicle.conf.example").read_text()
    loaded = {line.split("=", 1)[1].split(":", 1)[0] for line in dropin.splitlines() if line.startswith("LoadCredential=")}
    wanted = {"mavlink-signing.key", "zenoh-driver.key"}
    assert loaded == wanted
    assert 'signing_key_file = "/run/credentials/tvc.service/mavlink-signing.key"' in dropin
    assert "signing_required = true" in dropin
    driver = (ROOT / "config" / "zenoh-tls-example.json5").read_text()
    assert 'connect_private_key: "/run/credentials/tvc.service/zenoh-driver.key"' in driver
    security = (ROOT / "docs" / "security.md").read_text()
    for name in wanted:
        assert f"/run/credentials/tvc.service/{name}" in security
