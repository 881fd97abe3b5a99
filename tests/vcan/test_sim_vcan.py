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
    Command,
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
    frame_id,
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

    def collect(self, timeout_s, until, every=None):
        """Frames until ``until(frames)`` holds or the timeout; ``every``: frames to send every 5 ms meanwhile."""
        out, end, nxt = [], time.monotonic() + timeout_s, time.monotonic()
        while time.monotonic() < end and not until(out):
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


def heartbeats(msgs):
    """The newest heartbeat of each node."""
    return {m.node: m for m in msgs if isinstance(m, Heartbeat)}


def states(msgs):
    return {n: m.state for n, m in heartbeats(msgs).items()}


def all_in(state):
    return lambda msgs: states(msgs) == dict.fromkeys((1, 2, 3), state)


def test_two_processes_exchange_the_whole_protocol(vcan, sim_process):
    """Each exchange waits for its answer (at most 10 s, a generous bound on any host); the firmware's timing (its
    watchdogs' 200 and 300 ms) is the simulator's own tests', in virtual time (tests/integration/test_firmware_sim.py)."""
    c = Client(vcan)
    kin = Kinematics(load_config().geometry)
    msgs = c.collect(10, all_in(FirmwareState.IDLE))
    assert states(msgs) == dict.fromkeys((1, 2, 3), FirmwareState.IDLE)

    c.send(ParamWrite(1, ParamId.FEEDBACK_RATE_HZ, 50.0))
    c.send(ParamRead(2, ParamId.KP))
    c.send(Control(3, Action.SET_WATCHDOG, 300))
    c.send(Control(GROUP_NODE, Action.ENABLE))

    def answers(msgs):
        return {(m.node, m.param): m.value for m in msgs if isinstance(m, ParamAnswer)}

    msgs = c.collect(10, lambda m: len(answers(m)) >= 2)
    assert answers(msgs) == {(1, ParamId.FEEDBACK_RATE_HZ): 50.0, (2, ParamId.KP): 60000.0}

    target = kin.legs(0.06, -0.03)
    k = iter(range(10**6))

    def node_2_there(msgs):
        fb = [m for m in msgs if isinstance(m, Feedback) and m.node == 2]
        return len(fb) > 20 and fb[-1].state == FirmwareState.ENABLED and abs(fb[-1].length_mm - target[1]) <= 0.5

    msgs = c.collect(10, node_2_there, every=lambda: [GroupTarget(target, next(k))])
    assert node_2_there(msgs), [m for m in msgs if isinstance(m, Feedback) and m.node == 2][-1:]

    last_target = max(c.stamps[id(m)] for m in msgs if isinstance(m, Feedback))
    c.send(Target(1, 400.0, 1))  # outside the stroke: rejected
    c.send(ParamWrite(1, ParamId.KP, -5.0))  # refused: answered with the value in force

    def refused(msgs):
        return [(m.status, m.value) for m in msgs if isinstance(m, ParamAnswer) and m.param == ParamId.KP]

    def holding_feedback(msgs):
        return {m.node for m in msgs if isinstance(m, Feedback) and m.state == FirmwareState.HOLDING}

    def tripped(msgs):  # no targets: the watchdogs trip (heartbeats and feedback say so), the refusals are answered
        hb = heartbeats(msgs)
        return (
            all_in(FirmwareState.HOLDING)(msgs)
            and {1, 3} <= holding_feedback(msgs)
            and ErrorFlag.TARGET_OUT_OF_STROKE in hb[1].error_flags
            and refused(msgs)
        )

    msgs = c.collect(10, tripped)
    assert tripped(msgs), states(msgs)
    hb = heartbeats(msgs)
    assert hb[1].rejected_frames >= 1
    trip = {
        n: min(c.stamps[id(m)] for m in msgs if isinstance(m, Feedback) and m.node == n and m.state == FirmwareState.HOLDING)
        - last_target
        for n in (1, 3)
    }
    assert all(0.0 < s < 10.0 for s in trip.values()), trip  # held after the targets stopped, not before
    assert refused(msgs) == [(ParamStatus.OUT_OF_RANGE, 60000.0)]

    c.send(SimFault(2, FaultMode.JAM))  # jammed: asked to move, it stalls at the force limit and faults
    moved = kin.legs(0.0, 0.3)  # leg 2 asked 18 mm shorter

    def jammed(msgs):
        hb = heartbeats(msgs)
        return 2 in hb and hb[2].state == FirmwareState.FAULT and ErrorFlag.JAM in hb[2].error_flags

    msgs = c.collect(10, jammed, every=lambda: [GroupTarget(moved, next(k))])
    assert jammed(msgs), states(msgs)
    assert states(msgs)[1] == states(msgs)[3] == FirmwareState.ENABLED

    c.send(Control(GROUP_NODE, Action.ESTOP))
    msgs = c.collect(10, all_in(FirmwareState.ESTOP))
    assert states(msgs) == dict.fromkeys((1, 2, 3), FirmwareState.ESTOP)
    c.send(SimFault(2, FaultMode.NONE))
    c.send(Control(GROUP_NODE, Action.CLEAR_FAULT))  # e-stop and fault cleared: idle, brakes on
    msgs = c.collect(10, all_in(FirmwareState.IDLE))
    assert states(msgs) == dict.fromkeys((1, 2, 3), FirmwareState.IDLE)
    c.bus.shutdown()


def test_candump_decodes_with_the_dbc(vcan, sim_process):
    # the three actuators' 10 Hz heartbeats (a kernel filter for each), and candump exits after 12 of them
    heard = ",".join(f"{frame_id(n, Command.HEARTBEAT):03X}:7FF" for n in (1, 2, 3))
    raw = subprocess.run(["candump", "-L", "-n", "12", f"{vcan},{heard}"], capture_output=True, text=True, timeout=60).stdout
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "config/actuators.dbc"],
        input=raw,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "Heartbeat_1(" in r.stdout and "State: IDLE" in r.stdout, r.stdout[-2000:]
