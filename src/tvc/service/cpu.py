"""The service's own CPU, from thread CPU clocks: the loop thread's CPU per tick and each thread's share of a core.

The loop reads its thread's CPU clock once per tick, at the end of the work (``time.thread_time_ns``): the
difference between two reads is all the loop thread spent on one tick, its wait for the deadline and the frames
included. It goes into a ring of the last ``TICKS_KEPT`` ticks, and into one per half of the load monitor's work for
the ticks that did one; with the monitor in its own process, those rings get each half's CPU there (``half``). With
every tenth gathering of the counters (2 Hz) ``CpuMeter.view`` sorts the rings (median, p99, max) and reads every
Python thread's CPU clock and the process's: each thread's share of a core over the last ``WINDOW_S`` or a little
more, by thread name (the adapters' ``Worker.thread_name``: mavlink, zenoh, mcap, foxglove, script, firmware_sim).
The threads Python does not know (Zenoh's runtime) are the process's CPU less the threads it knows, under ``other``.
The simulator's thread (``tvc run --with-sim``) is reported apart and left out of the driver's total. A process of
the driver's (the load monitor's, with ``control.load_monitor_process``) is read by its process CPU clock
(``watch_process``) and counted in the driver's total under its name (``loads_process``).
"""

from __future__ import annotations

import threading
import time
from collections import deque

from tvc.io.counts import CpuStats, CpuView, ThreadCpu

TICKS_KEPT = 1000  # the loop's last 5 s at 200 Hz
HALVES_KEPT = 250  # each half of the load monitor's work: its last 5 s at 50 Hz
WINDOW_S = 1.0
LOOP = "loop"
OTHER = "other"  # the process's threads Python does not know (Zenoh's runtime), and threads that ended


def thread_clock(native_id: int) -> int:
    """The CPU clock of the thread with this kernel id (Linux: CPUCLOCK_PERTHREAD | CPUCLOCK_SCHED, as glibc's
    ``pthread_getcpuclockid`` makes it); unlike that call, safe for a thread that has ended (the read then fails)."""
    return (~native_id << 3) | 6


def process_clock(pid: int) -> int:
    """The CPU clock of the process with this id, all its threads (Linux: CPUCLOCK_SCHED, as glibc's
    ``clock_getcpuclockid`` makes it); any process's can be read, and the read fails once it has ended."""
    return (~pid << 3) | 2


def _name(thread_name: str) -> str:
    """A thread's name, "Thread-3 (target)" as its target's (Zenoh's callbacks run in pyo3-closure threads)."""
    head, sep, target = thread_name.partition(" (")
    return target.removesuffix(")") if sep and head.startswith("Thread-") else thread_name


class TickRing:
    """The last ``size`` values (ns), and their median, p99 and max on demand (a sort, at 2 Hz)."""

    def __init__(self, size: int = TICKS_KEPT) -> None:
        self._values = [0] * size
        self._next = 0
        self.count = 0  # values added since the start

    def add(self, value_ns: int) -> None:
        self._values[self._next] = value_ns
        self._next = (self._next + 1) % len(self._values)
        self.count += 1

    def stats(self) -> CpuStats | None:
        n = min(self.count, len(self._values))
        if n == 0:
            return None
        s = sorted(self._values[:n])
        return CpuStats(round(s[n // 2] / 1e3, 1), round(s[min(n - 1, int(0.99 * n))] / 1e3, 1), round(s[-1] / 1e3, 1), n)


class CpuMeter:
    """The loop's CPU per tick (``tick``, from the loop's thread) and every thread's share (``view``, from any)."""

    def __init__(self, simulator_threads: frozenset[str] = frozenset()) -> None:
        self.simulator_threads = simulator_threads
        self.ticks = TickRing(TICKS_KEPT)
        self.estimates = TickRing(HALVES_KEPT)
        self.tests = TickRing(HALVES_KEPT)
        self.loop_native_id: int | None = None
        self._start_ns = 0
        self._start_cpu: dict[str, int] = {}
        self._last_cpu_ns = 0
        self._window: deque[tuple[int, dict[str, int]]] = deque()
        self._seen: dict[int, tuple[str, int]] = {}  # each thread's last reading, by native id
        self._ended: dict[str, int] = {}  # the CPU of the threads that ended, by name: kept, not moved to ``other``
        self._processes: dict[str, tuple[int, int]] = {}  # (pid, its last reading) of each watched process, by name

    def start(self, now_ns: int) -> None:
        """In the loop's thread, before its first tick."""
        self.loop_native_id = threading.get_native_id()
        self._last_cpu_ns = time.thread_time_ns()
        self._start_ns = now_ns
        self._start_cpu = self._read()
        self._window.clear()

    def watch_process(self, name: str, pid: int) -> None:
        """Count another process of the driver's (the load monitor's) under ``name``, from its CPU clock."""
        self._processes[name] = (pid, 0)

    def tick(self, half: str | None = None) -> None:
        """At the end of a tick's work, in the loop's thread; ``half``: "estimate" or "test" when it did one."""
        cpu = time.thread_time_ns()
        used, self._last_cpu_ns = cpu - self._last_cpu_ns, cpu
        self.ticks.add(used)
        if half == "estimate":
            self.estimates.add(used)
        elif half == "test":
            self.tests.add(used)

    def half(self, half: str, cpu_ns: int) -> None:
        """A half of the load monitor's work done in its own process ("estimate" or "test"), with its CPU there."""
        (self.estimates if half == "estimate" else self.tests).add(cpu_ns)

    def _read(self) -> dict[str, int]:
        """Every thread's CPU (ns) by name, the loop's as ``loop``, the rest of the process's as ``other``."""
        out = dict(self._ended)
        known = sum(out.values())
        seen: dict[int, tuple[str, int]] = {}
        for t in threading.enumerate():
            tid = t.native_id
            if tid is None:
                continue
            try:
                ns = time.clock_gettime_ns(thread_clock(tid))
            except OSError:  # it ended since the enumeration (or not Linux: all of it goes to ``other``)
                continue
            name = LOOP if tid == self.loop_native_id else _name(t.name)
            out[name] = out.get(name, 0) + ns
            known += ns
            seen[tid] = (name, ns)
        for tid, (name, ns) in self._seen.items():
            if tid not in seen:  # ended since the last reading (the load monitor's worker stops before the last view)
                self._ended[name] = self._ended.get(name, 0) + ns
                out[name] = out.get(name, 0) + ns
                known += ns
        self._seen = seen
        out[OTHER] = max(0, time.process_time_ns() - known)  # read last: the threads ran on meanwhile
        for name, (pid, last) in self._processes.items():
            try:
                last = time.clock_gettime_ns(process_clock(pid))
            except OSError:  # it ended: its CPU until the last reading stays
                pass
            self._processes[name] = (pid, last)
            out[name] = out.get(name, 0) + last
        return out

    def view(self, now_ns: int) -> CpuView | None:
        """The figures now (None before ``start`` or the first tick); the shares over the last ``WINDOW_S``."""
        tick = self.ticks.stats()
        if tick is None:
            return None
        cpu = self._read()
        window = self._window
        window.append((now_ns, cpu))
        while len(window) > 2 and now_ns - window[1][0] >= WINDOW_S * 1e9:
            window.popleft()
        then_ns, before = window[0] if len(window) > 1 else (self._start_ns, self._start_cpu)
        span_ns = max(1, now_ns - then_ns)
        threads = []
        driver = simulator = 0.0
        for name in sorted(cpu):
            share = max(0, cpu[name] - before.get(name, 0)) / span_ns
            threads.append(ThreadCpu(name, round(share, 4), round((cpu[name] - self._start_cpu.get(name, 0)) / 1e9, 3)))
            if name in self.simulator_threads:
                simulator += share
            else:
                driver += share
        loop_cpu_s = (cpu.get(LOOP, 0) - self._start_cpu.get(LOOP, 0)) / 1e9
        return CpuView(
            tick_us=tick,
            mean_tick_us=round(loop_cpu_s * 1e6 / self.ticks.count, 1),
            estimate_us=self.estimates.stats(),
            test_us=self.tests.stats(),
            loop_share=round(max(0, cpu.get(LOOP, 0) - before.get(LOOP, 0)) / span_ns, 4),
            driver_share=round(driver, 4),
            simulator_share=round(simulator, 4) if self.simulator_threads else None,
            window_s=round(span_ns / 1e9, 3),
            run_s=round((now_ns - self._start_ns) / 1e9, 3),
            threads=tuple(threads),
        )
