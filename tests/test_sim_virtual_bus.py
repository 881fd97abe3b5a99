"""firmware_sim on python-can's virtual bus (one process, real threads and clock)."""

import time
import uuid

import can
import pytest

from firmware_sim.runner import SimRunner
from firmware_sim.sim import Simulator
from tvc.codec import GROUP_NODE, Action, Codec, Control, Feedback, FirmwareState, GroupTarget, Heartbeat, ParamAnswer, ParamId, ParamRead
from tvc.config import load_config
from tvc.kinematics import Kinematics


@pytest.fixture
def bus_pair():
    channel = f"tvc-test-{uuid.uuid4().hex}"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    client = can.Bus(interface="virtual", channel=channel)
    cfg = load_config()
    runner = SimRunner(Simulator(cfg, start_ns=time.monotonic_ns()), sim_bus).start()
    yield cfg, client
    runner.stop()
    sim_bus.shutdown()
    client.shutdown()


def collect(client, codec, seconds, send=None):
    out = []
    end = time.monotonic() + seconds
    next_send = time.monotonic()
    while time.monotonic() < end:
        if send and time.monotonic() >= next_send:
            for m in send():
                aid, data = codec.encode(m)
                client.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
            next_send += 0.005
        msg = client.recv(timeout=0.002)
        if msg is not None:
            out.append(codec.decode(msg.arbitration_id, bytes(msg.data)))
    return out


def test_client_and_simulator_exchange_the_protocol(bus_pair):
    cfg, client = bus_pair
    codec = Codec.from_file()
    kin = Kinematics(cfg.geometry)
    boot = collect(client, codec, 0.5)
    assert {m.node for m in boot if isinstance(m, Heartbeat)} == {1, 2, 3}
    counter = iter(range(10**6))
    msgs = collect(client, codec, 0.2, send=lambda: [Control(GROUP_NODE, Action.ENABLE), ParamRead(2, ParamId.KP)])
    assert any(isinstance(m, ParamAnswer) and m.value == 60000.0 for m in msgs)
    target = kin.legs(0.05, 0.0)
    msgs = collect(client, codec, 1.5, send=lambda: [GroupTarget(target, next(counter))])
    fbs = [m for m in msgs if isinstance(m, Feedback) and m.node == 1]
    assert len(fbs) > 200  # one per target at 200 Hz
    assert fbs[-1].state == FirmwareState.ENABLED
    assert fbs[-1].length_mm == pytest.approx(target[0], abs=1.0)
    assert fbs[0].length_mm == pytest.approx(322.49, abs=0.5)
