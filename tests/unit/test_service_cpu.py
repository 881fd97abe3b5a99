"""The CPU meter's parts in isolation: the ring's median, p99 and max, a thread's CPU clock, the threads' names."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tvc.io.counts import CpuStats
from tvc.service.cpu import CpuMeter, TickRing, _name, thread_clock


def test_the_ring_reports_the_median_p99_and_max_of_its_last_values():
    ring = TickRing(100)
    assert ring.stats() is None
    for v in range(1, 11):  # 1..10 µs
        ring.add(v * 1000)
    assert ring.stats() == CpuStats(median_us=6.0, p99_us=10.0, max_us=10.0, n=10)
    for v in range(1000, 1100):  # a full turn: only these 100 are kept
        ring.add(v * 1000)
    assert ring.stats() == CpuStats(median_us=1050.0, p99_us=1099.0, max_us=1099.0, n=100)
    assert ring.count == 110
    ring.add(5_000_000)  # the oldest (1000 µs) goes, the new maximum comes (p99 of 100 values: the 100th)
    assert ring.stats() == CpuStats(median_us=1051.0, p99_us=5000.0, max_us=5000.0, n=100)
    big = TickRing(1000)
    for v in range(1000):
        big.add(v * 1000)
    assert big.stats() == CpuStats(median_us=500.0, p99_us=990.0, max_us=999.0, n=1000)


def test_a_threads_clock_is_the_one_pthread_gives_and_fails_once_the_thread_ended():
    assert thread_clock(threading.get_native_id()) == time.pthread_getcpuclockid(threading.get_ident())
    box: list[int] = []
    t = threading.Thread(target=lambda: box.append(threading.get_native_id()))
    t.start()
    t.join()
    task = Path(f"/proc/self/task/{box[0]}")
    deadline = time.monotonic() + 10.0
    while task.exists() and time.monotonic() < deadline:  # join returns before the kernel's task is gone
        time.sleep(0.001)
    assert not task.exists()
    try:
        time.clock_gettime_ns(thread_clock(box[0]))
    except OSError:
        pass
    else:  # the kernel reused the id meanwhile: not this test's concern, but it judged nothing
        raise AssertionError("the ended thread's id was taken again before the read")


def test_a_threads_share_and_cpu_come_from_its_own_clock_the_simulator_apart():
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            pass

    meter = CpuMeter(frozenset({"spinner"}))
    meter.start(time.monotonic_ns())
    spinner = threading.Thread(target=spin, name="spinner", daemon=True)
    spinner.start()
    try:
        time.sleep(0.3)
        meter.tick()
        view = meter.view(time.monotonic_ns())
    finally:
        stop.set()
        spinner.join()
    assert view is not None
    threads = {t.name: t for t in view.threads}
    assert {"loop", "spinner", "other"} <= set(threads)
    assert threads["spinner"].cpu_s > 0.0 and 0.0 < threads["spinner"].share <= 1.05
    assert view.simulator_share == threads["spinner"].share
    assert abs(view.driver_share - sum(t.share for n, t in threads.items() if n != "spinner")) < 1e-3
    assert view.tick_us.n == 1 and view.estimate_us is None and view.test_us is None


def test_thread_names_from_their_target():
    assert _name("Thread-3 (pyo3-closure)") == "pyo3-closure"
    assert _name("mcap") == "mcap"
    assert _name("MainThread") == "MainThread"


@pytest.mark.parallel
def test_a_watched_process_counts_in_the_drivers_share_from_its_clock_and_keeps_its_cpu_once_ended():
    """The load monitor's process (``control.load_monitor_process``) in the service's own figures: its CPU clock read
    from the service, what the process itself reads of its clock, counted in the driver's share, kept after it ends."""
    child = subprocess.Popen([sys.executable, "-c", SPIN_THEN_WAIT], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        meter = CpuMeter()
        meter.start(time.monotonic_ns())
        meter.watch_process("loads_process", child.pid)
        assert child.stdout is not None
        own_ns = int(child.stdout.readline())  # the child's process_time_ns after 0.2 s of CPU, then it waits
        meter.tick()
        view = meter.view(time.monotonic_ns())
    finally:
        child.communicate("", timeout=30)  # stdin closed: it ends
    assert view is not None
    threads = {t.name: t for t in view.threads}
    # watched after the start: its whole CPU; the meter read the clock after the child's own read, and the child
    # only wrote a line since (well under 20 ms)
    assert own_ns / 1e9 - 0.001 <= threads["loads_process"].cpu_s <= own_ns / 1e9 + 0.02
    assert abs(view.driver_share - sum(t.share for t in view.threads)) < 1e-3
    assert threads["loads_process"].share > 0.0
    after = meter.view(time.monotonic_ns())  # the process has ended: the read fails, its CPU stays
    assert after is not None
    assert {t.name: t for t in after.threads}["loads_process"].cpu_s == threads["loads_process"].cpu_s


SPIN_THEN_WAIT = """
import sys, time
while time.process_time() < 0.2:
    pass
print(time.process_time_ns(), flush=True)
sys.stdin.read()
"""
