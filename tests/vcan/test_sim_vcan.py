"""`tvc sim` as its own process on vcan, and a test client speaking the whole protocol through the kernel."""

import json
import subprocess
import sys
import time

import can
import pytest

from tests.support.processes import tvc_argv
from tvc.config import load_config
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import (
    GROUP_NODE,
    Action,
    Codec,
    CodecError,
    Control,
    ErrorFlag,
    FaultMode,
    Feedback,
    FirmwareState,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamId,
    ParamRead,
    ParamStatus,
    ParamWrite,
    SimFault,
    Target,
)

pytestmark = pytest.mark.vcan


@pytest.fixture
def sim_process(vcan):
    p = subprocess.Popen(tvc_argv(["sim", "--interface", "socketcan", "--channel", vcan]), stderr=subprocess.PIPE, text=True)
    line = p.stderr.readline()
    assert json.loads(line)["event"] == "started", line
    yield p
    p.terminate()
    assert p.wait(10) == 0
    p.stderr.close()


class Client:
    def __init__(self, channel):
        self.bus = can.Bus(interface="socketcan", channel=channel)
        self.codec = Codec.from_file()
        self.counter = 0
        self.stamps = {}

    def send(self, msg):
        aid, data = self.codec.encode(msg)
        self.bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))

    def collect(self, seconds, every=None):
        out, end, nxt = [], time.monotonic() + seconds, time.monotonic()
        while time.monotonic() < end:
            if every and time.monotonic() >= nxt:
                for m in every():
                    self.send(m)
                nxt += 0.005
            m = self.bus.recv(timeout=0.001)
            if m is not None:
                try:
                    decoded = self.codec.decode(m.arbitration_id, bytes(m.data))
                except CodecError:
                    decoded = m
                self.stamps[id(decoded)] = m.timestamp  # the kernel's receive time
                out.append(decoded)
        return out


def test_two_processes_exchange_the_whole_protocol(vcan, sim_process):
    c = Client(vcan)
    kin = Kinematics(load_config().geometry)
    msgs = c.collect(0.6)
    hbs = [m for m in msgs if isinstance(m, Heartbeat)]
    assert {m.node for m in hbs} == {1, 2, 3} and hbs[-1].state == FirmwareState.IDLE

    c.send(ParamWrite(1, ParamId.FEEDBACK_RATE_HZ, 50.0))
    c.send(ParamRead(2, ParamId.KP))
    c.send(Control(3, Action.SET_WATCHDOG, 300))
    c.send(Control(GROUP_NODE, Action.ENABLE))
    msgs = c.collect(0.3)
    answers = {(m.node, m.param): m.value for m in msgs if isinstance(m, ParamAnswer)}
    assert answers == {(1, ParamId.FEEDBACK_RATE_HZ): 50.0, (2, ParamId.KP): 60000.0}

    target = kin.legs(0.06, -0.03)
    k = iter(range(10**6))
    msgs = c.collect(2.0, every=lambda: [GroupTarget(target, next(k))])
    fb = [m for m in msgs if isinstance(m, Feedback) and m.node == 2]
    assert len(fb) > 150 and fb[-1].state == FirmwareState.ENABLED
    assert fb[-1].length_mm == pytest.approx(target[1], abs=0.5)

    last_target = max(c.stamps[id(m)] for m in msgs if isinstance(m, Feedback))
    c.send(Target(1, 400.0, 1))  # outside the stroke: rejected
    c.send(ParamWrite(1, ParamId.KP, -5.0))  # refused: answered with the value in force
    msgs = c.collect(0.6)  # no targets: the watchdogs trip, node 3's 100 ms later (SET_WATCHDOG 300)
    hb = {m.node: m for m in msgs if isinstance(m, Heartbeat)}
    assert ErrorFlag.TARGET_OUT_OF_STROKE in hb[1].error_flags and hb[1].rejected_frames >= 1
    assert all(hb[n].state == FirmwareState.HOLDING for n in (1, 2, 3))
    trip = {
        n: min(c.stamps[id(m)] for m in msgs if isinstance(m, Feedback) and m.node == n and m.state == FirmwareState.HOLDING)
        - last_target
        for n in (1, 3)
    }
    assert 0.15 < trip[1] < 0.3 and 0.07 < trip[3] - trip[1] < 0.13, trip
    refused = [m for m in msgs if isinstance(m, ParamAnswer) and m.param == ParamId.KP]
    assert [(m.status, m.value) for m in refused] == [(ParamStatus.OUT_OF_RANGE, 60000.0)]

    c.send(SimFault(2, FaultMode.JAM))  # jammed: asked to move, it stalls at the force limit and faults
    moved = kin.legs(0.0, 0.3)  # leg 2 asked 18 mm shorter
    msgs = c.collect(3.0, every=lambda: [GroupTarget(moved, next(k))])
    last = {m.node: m for m in msgs if isinstance(m, Heartbeat)}
    assert last[2].state == FirmwareState.FAULT and ErrorFlag.JAM in last[2].error_flags
    assert last[1].state == last[3].state == FirmwareState.ENABLED

    c.send(Control(GROUP_NODE, Action.ESTOP))
    msgs = c.collect(0.3)
    last = {m.node: m.state for m in msgs if isinstance(m, Heartbeat)}
    assert last == {1: FirmwareState.ESTOP, 2: FirmwareState.ESTOP, 3: FirmwareState.ESTOP}
    c.send(SimFault(2, FaultMode.NONE))
    c.send(Control(GROUP_NODE, Action.CLEAR_FAULT))  # e-stop and fault cleared: idle, brakes on
    msgs = c.collect(0.3)
    assert {m.node: m.state for m in msgs if isinstance(m, Heartbeat)} == {n: FirmwareState.IDLE for n in (1, 2, 3)}
    c.bus.shutdown()


def test_candump_decodes_with_the_dbc(vcan, sim_process):
    dump = subprocess.Popen(["candump", "-L", vcan], stdout=subprocess.PIPE, text=True)
    time.sleep(0.6)
    dump.terminate()
    raw = dump.communicate(timeout=5)[0]
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "config/actuators.dbc"],
        input=raw,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "Heartbeat_1(" in r.stdout and "State: IDLE" in r.stdout, r.stdout[-2000:]
