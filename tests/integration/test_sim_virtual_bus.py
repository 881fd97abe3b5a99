"""firmware_sim on python-can's virtual bus (one process, real threads and clock): the protocol, a stall, the loads' frames."""

import time
import uuid

import can
import pytest

from firmware_sim.plant import ExtraLoads
from firmware_sim.runner import SimRunner
from firmware_sim.sim import Simulator
from tests.support.waits import until
from tvc.config import load_config
from tvc.mechanism.kinematics import Kinematics
from tvc.protocol.codec import (
    GROUP_NODE,
    Action,
    Codec,
    Control,
    FaultMode,
    Feedback,
    FirmwareState,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamId,
    ParamRead,
    SimFault,
    SimLoad,
    SimLoadQuantity,
)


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


def collect(client, codec, seconds, send=None, sent=None):
    """What came in ``seconds``, sending ``send()``'s messages every 5 ms (each appended to ``sent``)."""
    out = []
    end = time.monotonic() + seconds
    next_send = time.monotonic()
    while time.monotonic() < end:
        if send and time.monotonic() >= next_send:
            for m in send():
                if sent is not None:
                    sent.append(m)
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
    sent = []
    msgs = collect(client, codec, 1.5, send=lambda: [GroupTarget(target, next(counter))], sent=sent)
    fbs = [m for m in msgs if isinstance(m, Feedback) and m.node == 1]
    assert 0.5 * len(sent) <= len(fbs) <= len(sent) + 20, (len(fbs), len(sent))  # one per target (the last in flight)
    assert fbs[-1].state == FirmwareState.ENABLED
    assert fbs[-1].length_mm == pytest.approx(target[0], abs=1.0)
    assert fbs[0].length_mm == pytest.approx(322.49, abs=0.5)


class StallingBus(can.BusABC):
    """A virtual bus whose receive stalls the runner once, as a starved process is stalled."""

    def __init__(self, channel, stall_s):
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.stall_s, self.stall_at = stall_s, None
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        if self.stall_at is not None and time.monotonic() >= self.stall_at:
            self.stall_at = None
            time.sleep(self.stall_s)
        return self.inner._recv_internal(timeout)

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


def test_after_a_stall_the_simulator_sends_its_newest_feedback_not_a_backlog():
    channel = f"tvc-stall-{uuid.uuid4().hex}"
    sim_bus, client = StallingBus(channel, 0.2), can.Bus(interface="virtual", channel=channel)
    codec = Codec.from_file()
    runner = SimRunner(Simulator(load_config(), start_ns=time.monotonic_ns()), sim_bus).start()
    try:
        time.sleep(0.5)
        arrivals = []
        start = time.monotonic()
        sim_bus.stall_at = start + 0.1  # frames from before the stall are in the record too
        while time.monotonic() < start + 0.7:
            m = client.recv(timeout=0.01)
            if m is not None and isinstance(codec.decode(m.arbitration_id, bytes(m.data)), Feedback):
                arrivals.append((m.timestamp, m.arbitration_id >> 5))  # stamped by the sender: when it was sent
    finally:
        runner.stop()
        sim_bus.shutdown()
        client.shutdown()
    gap = max(range(1, len(arrivals)), key=lambda k: arrivals[k][0] - arrivals[k - 1][0])
    burst = [n for t, n in arrivals[gap:] if t - arrivals[gap][0] < 0.003]  # what went out at once after the stall
    assert arrivals[gap][0] - arrivals[gap - 1][0] > 0.15  # the stall
    assert max(burst.count(n) for n in (1, 2, 3)) <= 2  # not 20 readings per node computed while catching up
    assert runner.backlog_dropped >= 3 * 15  # ~20 per node at 100 Hz over 0.2 s, dropped


def test_sim_load_and_friction_frames_over_the_python_can_virtual_bus():
    channel = f"tvc-test-{uuid.uuid4().hex}"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    client = can.Bus(interface="virtual", channel=channel)
    sim = Simulator(load_config(), start_ns=time.monotonic_ns())
    runner = SimRunner(sim, sim_bus).start()
    codec = Codec.from_file()
    try:
        for msg in (SimLoad(SimLoadQuantity.THRUST, 50.0), SimLoad(SimLoadQuantity.LATERAL_J, 20.0)):
            aid, data = codec.encode(msg)
            client.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
        aid, data = codec.encode(SimFault(2, FaultMode.VISCOUS_FRICTION, 200.0))
        client.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
        assert until(lambda: sim.plant.extra.viscous_nsm[1] == 200.0, 10.0)  # the frames are taken in order
        assert sim.plant.thrust_n == 50.0
        assert sim.plant.extra == ExtraLoads(lateral_n=(0.0, 20.0), viscous_nsm=(0.0, 200.0, 0.0))
    finally:
        runner.stop()
        sim_bus.shutdown()
        client.shutdown()


class HostClock:
    """The runner's clock (``firmware_sim.runner.time``) on a host where a physics step costs ``step_s`` of real time
    and a hand-over lasts ``handover_s``; counts the hand-overs and the most steps a catch-up ran between two."""

    def __init__(self, sim, step_s, handover_s):
        self.now_ns, self.handovers, self.run, self.most_run = 0, 0, 0, 0
        step = sim.step

        def costly_step():
            self.now_ns += round(step_s * 1e9)
            self.run += 1
            self.most_run = max(self.most_run, self.run)
            return step()

        sim.step = costly_step
        self.handover_ns = round(handover_s * 1e9)

    def monotonic_ns(self):
        return self.now_ns

    def sleep(self, seconds):
        self.now_ns += self.handover_ns
        self.handovers += 1
        self.run = 0


def catch_ups(monkeypatch, step_s, handover_s, rounds, behind_s=0.02, wake_s=0.001):
    """``rounds`` catch-ups of a runner that starts ``behind_s`` behind real time and waits ``wake_s`` between them:
    the clock and the lag after each."""
    sim = Simulator(load_config(), start_ns=0)
    clock = HostClock(sim, step_s, handover_s)
    monkeypatch.setattr("firmware_sim.runner.time", clock)
    runner = SimRunner(sim, can.Bus(interface="virtual", channel=f"tvc-catch-up-{uuid.uuid4().hex}"))
    clock.now_ns = round(behind_s * 1e9)
    lags_ms = []
    for _ in range(rounds):
        clock.run = 0
        runner._catch_up(clock.now_ns, clock.now_ns)  # the simulator's clock and the monotonic one share their zero
        clock.now_ns += round(wake_s * 1e9)
        lags_ms.append((clock.now_ns - sim.now_ns) / 1e6)
        if lags_ms[-1] > 1000.0:  # falling behind for good: every further catch-up would be longer
            break
    runner.bus.shutdown()
    return clock, lags_ms


def test_catching_up_the_simulator_hands_the_interpreter_over_every_second_step(monkeypatch):
    # a host where the driver's loop takes the interpreter for 0.5 ms at each hand-over: the 20 ms behind are
    # caught up two steps at a time, never more between two hand-overs, and the lag stays within a wake or two
    clock, lags_ms = catch_ups(monkeypatch, step_s=150e-6, handover_s=500e-6, rounds=20)
    assert clock.most_run == 2
    assert clock.handovers >= 9  # the first catch-up alone: 20 steps, 10 chunks
    assert lags_ms[0] < 10.0 and max(lags_ms[5:]) < 2.5


def test_on_a_starved_host_the_catch_up_runs_in_one_go_and_the_lag_stays_bounded(monkeypatch):
    # each hand-over lasts 5 ms: two steps at a time, the simulator would lose 3 ms on every chunk and fall ever
    # further behind (its actuators silent to the driver); it hands over once a catch-up, runs the rest at once
    clock, lags_ms = catch_ups(monkeypatch, step_s=150e-6, handover_s=5e-3, rounds=50)
    assert clock.handovers <= 50
    assert len(lags_ms) == 50 and max(lags_ms[10:]) < 9.0 and lags_ms[-1] <= lags_ms[0]
