"""The load monitor in a process of its own (``tvc.service.loads_worker``): the same records as in the step, the
findings and the records fed back into the next step, a tare asked through the step."""

import math
import time
from dataclasses import replace

import pytest

from firmware_sim.plant import ExtraLoads
from tests.support.loads import fly
from tests.support.response import duct_rig
from tvc.control.driver import Driver, LoadsFeed, StepInput, TareNote, TareOutcome
from tvc.control.fouling import LoadMonitor
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import Fault
from tvc.control.tick import Requests
from tvc.faults import FaultKind
from tvc.service.loads_worker import LoadsWorker, decode, encode, feed, pack


def _flown():
    """6 s of a 12° sweep in virtual time with the monitor in the step, 25 N of lateral load from 4 s: every step's
    (time, status) from the first and the monitor's records."""
    rig = duct_rig(monitor=True, sim={"mismatch": {"force_noise_n": 2.0}}).active()
    w = 2 * math.pi * 0.75

    def sweep(t_s: float) -> Setpoint:
        return Setpoint(SetpointMode.ANGLE, rig.now_ns, "test", math.radians(12.0) * math.sin(w * t_s), 0.0)

    fly(rig, 4.0, sweep)
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(25.0, 0.0)))
    fly(rig, 2.0, sweep)
    assert rig.loop.now_ns == len(rig.outputs) * rig.period_ns  # every tick one period after the last
    samples = [((i + 1) * rig.period_ns, o.status) for i, o in enumerate(rig.outputs)]
    records = [o.loads for o in rig.outputs if o.loads is not None]
    return rig, samples, records


@pytest.fixture(scope="module")
def flown():
    return _flown()


@pytest.mark.parallel
def test_the_monitor_fed_the_steps_samples_makes_the_steps_records_bit_for_bit(flown):
    """Both halves at once on a packed sample (the process's way) against one half a step (the step's way)."""
    rig, samples, records = flown
    monitor, findings, made = LoadMonitor(rig.cfg), (), []
    for now_ns, status in samples:
        m = feed(monitor, pack(now_ns, status, False), findings)
        if m is not None:
            findings = m.findings if m.findings is not None else findings
            if m.record is not None:
                made.append(m.record)
    # the same records; the last estimate's test, which the step does a tick later, the process has done already
    assert len(records) > 150 and made[: len(records)] == records and len(made) - len(records) <= 1
    assert any(f.kind == FaultKind.DUCT_FOULING for f in findings)  # found, and fed back as the findings


@pytest.mark.parallel
def test_a_result_reads_back_equal_a_record_alone_packed_the_rest_pickled(flown):
    """What the process sends (``encode``) and the service reads (``decode``, with the findings it received last)."""
    rig, samples, _ = flown
    monitor, sent, received, kinds, timed = LoadMonitor(rig.cfg), (), (), [], 0
    for now_ns, status in samples:
        made = feed(monitor, pack(now_ns, status, False), sent)
        if made is None:
            continue
        message = encode(made, sent)
        kinds.append(message[:1])
        back = decode(message, received)
        assert back == made  # the record's floats bit for bit, its findings those the service has, the halves' CPU
        if made.findings is not None:
            sent = received = made.findings
        if made.record is not None:  # both halves were done for it, each timed in this thread's CPU clock
            assert 0 < made.estimate_cpu_ns < 1_000_000_000 and 0 < made.test_cpu_ns < 1_000_000_000, made
            timed += 1
    assert kinds.count(b"R") > 150 and kinds.count(b"P") == 1  # the duct finding raised goes pickled, with its record
    assert timed == len(kinds)
    assert len(message) < 300 and len(encode(replace(made, error="boom"), sent)) > 300


def test_the_process_returns_the_records_and_the_findings_and_ends_with_the_service(flown):
    rig, samples, records = flown
    worker = LoadsWorker(rig.cfg).start()
    got, findings, halves = [], (), []

    def take() -> bool:
        nonlocal findings
        halves.extend(worker.take_halves())  # what the loop gives its CPU meter, once a step
        fed = worker.take()  # as the loop does, once a step
        if fed is None:
            return False
        findings = fed.findings
        if fed.record is not None:
            got.append(fed.record)
        return True

    try:
        assert worker.ready.wait(60.0)  # the process has imported its modules and built its monitor
        for now_ns, status in samples:
            worker.submit(now_ns, status)
            take()
            time.sleep(0.0025)  # twice real time: the pipe holds 5 s of samples the process has not read yet
        worker.submit(samples[-1][0] + rig.period_ns, samples[-1][1], tare=True)  # flushes the last batch
        deadline = time.monotonic() + 60.0
        while len(got) < len(records) + 1 and time.monotonic() < deadline:
            if not take():
                time.sleep(0.01)
        assert worker.dropped == 0 and worker.sent == len(samples) + 1
        assert got[: len(records)] == records
        halves.extend(worker.take_halves())  # each record's two halves, in order, with their CPU in the process
        assert [h for h, _ in halves[: 2 * len(records)]] == ["estimate", "test"] * len(records)
        assert all(0 < ns < 1_000_000_000 for _, ns in halves) and worker.take_halves() == []
        assert any(f.kind == FaultKind.DUCT_FOULING for f in findings)
        health = worker.health()
        assert health.alive and health.error is None and health.name == "loads"
    finally:
        worker.stop()
    assert not worker.health().alive and worker._process is None


@pytest.mark.parallel
def test_a_driver_with_the_monitor_elsewhere_takes_its_feed_and_asks_for_the_tare(flown):
    rig = flown[0]
    driver = Driver(rig.cfg, rig.sim.codec, loads_elsewhere=True)
    assert driver.loads is None and driver.loads_elsewhere
    finding = Fault(FaultKind.DUCT_FOULING, None, "lateral 21 N")
    record = flown[2][0]
    out = driver.step(StepInput(5_000_000, 5_000_000, loads_feed=LoadsFeed((finding,), record, None, "boom")))
    assert out.loads is record and finding in out.status.faults
    assert [type(n).__name__ for n in out.notes] == ["LoadsFailed"]
    out = driver.step(StepInput(10_000_000, 5_000_000))  # no feed: the findings stay
    assert finding in out.status.faults and out.loads is None
    out = driver.step(StepInput(15_000_000, 5_000_000, requests=Requests(tare=True)))
    assert not out.loads_tare and out.notes == (TareNote(TareOutcome.REFUSED, "the service is waiting, not active"),)
