"""The CAN fuzz of issue 15.8 in one process on python-can's virtual bus, so the default run covers the decoders.

The driver (``build`` with its loop in a thread) and the simulator (``SimRunner``) on one virtual channel, and a
seeded fuzzer on a third bus of that channel, which also reads every GroupTarget the driver sends. The same
phases as the vcan fuzz (``tests/vcan/test_fuzz_can.py``, separate processes on the kernel's CAN stack).
"""

import io
import json
import threading
import time
import uuid

import can
import pytest

from firmware_sim.runner import SimRunner
from firmware_sim.sim import Simulator
from tests.support.can_fuzz import CanFuzzer, frames_per_s
from tvc.config import load_config
from tvc.io.log import EventLog
from tvc.protocol.codec import (
    GROUP_NODE,
    Codec,
    CodecError,
    Command,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamId,
    ParamStatus,
    split_id,
)
from tvc.service.app import build

SEED = 1508
GAINS = (ParamId.KP, ParamId.KI, ParamId.KD)


class Listener:
    """Every frame the fuzzer's bus hears (the driver's and the simulator's, not its own), decoded where it can be."""

    def __init__(self, bus, codec):
        self.bus, self.codec = bus, codec
        self.targets, self.heartbeats, self.heard = [], [], []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            try:
                m = self.codec.decode(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
            except CodecError:
                continue
            if isinstance(m, GroupTarget):
                self.targets.append((time.monotonic(), m.lengths_mm))
            elif isinstance(m, Heartbeat):
                self.heartbeats.append((time.monotonic(), m))
            if split_id(msg.arbitration_id)[1] == Command.FEEDBACK and len(self.heard) < 200:
                self.heard.append((msg.arbitration_id, bytes(msg.data), False))


@pytest.fixture
def rig():
    cfg = load_config(overrides={"mavlink": {"enabled": False}, "telemetry": {"zenoh_enabled": False, "record": False}})
    codec = Codec.from_file()
    channel = f"tvc-fuzz-{uuid.uuid4().hex[:8]}"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    runner = SimRunner(Simulator(cfg, codec, start_ns=time.monotonic_ns()), sim_bus).start()
    logged = io.StringIO()
    built = build(cfg, interface="virtual", channel=channel, log=EventLog("tvc", logged))
    loop = threading.Thread(target=built.service.run, daemon=True)
    loop.start()
    fuzz_bus = can.Bus(interface="virtual", channel=channel)
    listener = Listener(fuzz_bus, codec)
    yield cfg, built.service, runner, fuzz_bus, listener, logged, loop
    listener.stop.set()
    listener.thread.join(2)
    built.service.requests.stop()
    loop.join(10)
    built.close()
    runner.stop()
    for b in (fuzz_bus, sim_bus):
        b.shutdown()


def _send(bus, frames):
    for aid, data, ext in frames:
        bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=ext))


def _wait(pred, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not pred():
        time.sleep(0.01)
    return pred()


def _state(service):
    st = service.status()
    return None if st is None else st.state.value


def _can_rejected(service):
    st = service.status()
    return {} if st is None or st.rejected is None else dict(st.rejected.can)


def _events(logged, event):
    return [e for e in (json.loads(line) for line in logged.getvalue().splitlines()) if e.get("event") == event]


def _faults(logged):
    return [(e["kind"], e.get("leg"), e.get("detail")) for e in _events(logged, "fault")][-6:]


def test_the_driver_and_the_simulator_survive_a_seeded_can_fuzz(rig):
    cfg, service, runner, bus, listener, logged, loop = rig
    fuzz = CanFuzzer(SEED, Codec.from_file(), cfg.can.node_ids)
    assert _wait(lambda: _state(service) == "active", 20.0), service.status()
    time.sleep(0.3)

    # 1. junk, heartbeats from unknown nodes, stale and replayed frames: rejected and counted, nothing moves
    before = sum(_can_rejected(service).values())
    expected = 0
    for _ in range(10):
        frames = [fuzz.junk() for _ in range(300)] + [fuzz.foreign_heartbeat() for _ in range(20)]
        expected += sum(1 for aid, _, ext in frames if ext or split_id(aid)[0] != GROUP_NODE)  # group frames: the driver's
        _send(bus, frames)
        _send(bus, [fuzz.stale(f) for f in listener.heard[-20:]] + listener.heard[-20:])  # accepted: they look real
        time.sleep(0.02)
    assert _wait(lambda: sum(_can_rejected(service).values()) - before >= expected, 10.0)
    rejected = _can_rejected(service)
    assert sum(rejected.values()) - before == expected  # every one, each under its reason
    assert rejected["bad_length"] > 100 and rejected["unknown_id"] > 300 and rejected["foreign"] > 1000
    # nothing of it is a fault; but the simulator shares this process, and a slow CI host starved it for 106 ms
    # under the junk: all three legs silent at once (the host's), then active again; no other kind
    assert {e["kind"] for e in _events(logged, "fault")} <= {"silent"}, _faults(logged)
    assert _wait(lambda: _state(service) == "active", 20.0), _faults(logged)

    # 2. forged feedback with wild lengths for leg 2, and answers with non-finite values: the faults the table names
    # (the driver uses the newest feedback at each tick: the forger outpaces the real leg, 1 kHz for 0.3 s)
    start = time.monotonic()
    while time.monotonic() - start < 0.3:
        _send(bus, [fuzz.forged_feedback(2, 0.0 if time.monotonic() - start < 0.15 else 1048.575), fuzz.forged_param_answer(2)])
        time.sleep(0.001)
    assert _wait(lambda: any(e["kind"] == "out_of_stroke" and e.get("leg") == 1 for e in _events(logged, "fault")), 10.0), (
        logged.getvalue()[-3000:],
        service.status(),
    )
    assert any(e["state"] == "disabled" for e in _events(logged, "state"))  # out_of_stroke = "disable" (config)
    assert _wait(lambda: _state(service) == "active", 20.0)  # the real readings return: re-enabled
    # the forged answers' NaN, ±inf, ±3.4e38, 1e-45 and -0.0 are no actuator's gains: rejected, counted, not adopted
    # (a Kp of 1e-45 N/m once made the feedforward's offset G/Kp drive leg 2 to the stroke's end in the flood below).
    # Few of the random ones are OK answers for a gain; these are, for every leg
    codec = Codec.from_file()
    forged = [ParamAnswer(n, p, ParamStatus.OK, v) for n in cfg.can.node_ids for p in GAINS for v in (1e-45, 3.4e38, -0.0)]
    _send(bus, [(*codec.encode(m), False) for m in forged])
    assert _wait(lambda: _can_rejected(service).get("implausible_gain", 0) >= len(forged), 10.0), _can_rejected(service)
    configured = (cfg.actuator.pid_p, cfg.actuator.pid_i, cfg.actuator.pid_d)
    assert all((g.kp, g.ki, g.kd) == configured for g in service.core.gains), service.core.gains

    # 3. a flood at 50 % of a 1 Mbit/s bus for 1 s (junk and unknown nodes' heartbeats)
    rate = frames_per_s(0.5)
    total = round(rate)  # 1 s of it, paced; a slow CI host's sender in this process needs a little longer
    start = time.monotonic()
    sent = 0
    while sent < total:
        due = min(total, int((time.monotonic() - start) * rate)) - sent
        _send(bus, [fuzz.junk() if i % 2 else fuzz.foreign_heartbeat() for i in range(due)])
        sent += due
        time.sleep(0.002)
    assert _wait(lambda: _state(service) == "active", 20.0), _faults(logged)  # at most a silent hold, as in 1.

    # 4. well-formed frames in the driver's direction with random fields, for the simulator
    _send(bus, [fuzz.to_actuators() for _ in range(2000)])
    end_hb = time.monotonic()
    talking = lambda: {m.node for t, m in listener.heartbeats if t > end_hb} == set(cfg.can.node_ids)  # noqa: E731
    assert _wait(talking, 10.0)  # the simulator still talks

    assert loop.is_alive() and runner._thread.is_alive()  # both survive
    assert listener.targets and all(
        cfg.limits.stroke_min_mm <= x <= cfg.limits.stroke_max_mm for _, lengths in listener.targets for x in lengths
    )
    records = [json.loads(line) for line in logged.getvalue().splitlines()]
    assert not [r for r in records if str(r.get("event", "")).endswith("_failed")]  # no handler, send or receive failed
