"""The service's own CPU figures (``loop.cpu``) against the kernel's: `tvc run --with-sim --script circle` in this
process, recording on, the load monitor on; its figures read from the status it publishes, and each thread's
CPU from /proc/self/task/TID/stat over the same window. Bounds are wide: they judge that the figures are the
right threads' and the right size, on a host that gives the process part of a core."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from tests.support.rig import RunningService
from tvc.io.counts import CpuView

TICKS_S = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(tid: int) -> float:
    """A thread's user + system time from /proc (clock ticks, 10 ms)."""
    fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_S  # utime, stime: fields 14 and 15 of stat


def cpu_view(run: RunningService, timeout_s: float = 30.0) -> CpuView:
    """The newest published ``loop.cpu`` once there is one (and at least 100 ticks in its ring)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = run.service.status()
        cpu = None if status is None or status.loop is None else status.loop.cpu
        if cpu is not None and cpu.tick_us.n >= 100:
            return cpu
        time.sleep(0.02)
    raise AssertionError(f"no CPU figures in the status within {timeout_s} s")


def by_name(view: CpuView) -> dict[str, float]:
    return {t.name: t.cpu_s for t in view.threads}


def test_the_services_cpu_figures_are_its_threads_as_the_kernel_counts_them(tmp_path):
    overrides = {
        "mavlink": {"enabled": False},
        "telemetry": {"zenoh_enabled": False, "record": True, "record_dir": str(tmp_path)},
        "control": {"load_monitor": True, "load_monitor_process": False},  # its halves in the loop, each measured there
    }
    with RunningService(tmp_path, overrides, script_name="circle") as run:
        first = cpu_view(run)
        sim = next(t for t in threading.enumerate() if t.name == "firmware_sim")
        mcap = next(t for t in threading.enumerate() if t.name == "mcap")
        tids = {"loop": run.thread.native_id, "firmware_sim": sim.native_id, "mcap": mcap.native_id}
        proc0 = {name: proc_cpu_s(tid) for name, tid in tids.items() if tid is not None}
        time.sleep(3.0)
        proc1 = {name: proc_cpu_s(tid) for name, tid in tids.items() if tid is not None}
        last = run.service.status()
        assert last is not None and last.loop is not None and last.loop.cpu is not None
        view = last.loop.cpu
        period_us = 1e6 / run.service.cfg.control.rate_hz
    assert set(proc0) == set(tids)
    # present and plausible
    tick = view.tick_us
    assert 100 <= tick.n <= 1000
    assert 0.0 < tick.median_us <= tick.p99_us <= tick.max_us
    assert tick.median_us < period_us  # CPU, not wall time: another process's load does not count
    assert 0.0 < view.mean_tick_us < period_us
    assert view.estimate_us is not None and view.test_us is not None  # the monitor's halves, each measured
    assert 0.5 <= view.window_s <= 3.0
    names = {t.name for t in view.threads}
    assert {"loop", "firmware_sim", "mcap", "script", "other"} <= names
    for t in view.threads:
        assert 0.0 <= t.share <= 1.1, t
    # the simulator's thread is reported apart and left out of the driver's total
    shares = {t.name: t.share for t in view.threads}
    assert view.simulator_share == shares["firmware_sim"] > 0.0
    assert abs(view.driver_share - (sum(shares.values()) - shares["firmware_sim"])) < 0.002
    assert 0.0 < view.loop_share == shares["loop"] <= view.driver_share
    # each thread's CPU over the window as the kernel counts it (the status is at most a counters' period older
    # than the reads: 50 ms of a thread that has less than a core; /proc counts in 10 ms ticks)
    a, b = by_name(first), by_name(view)
    for name in tids:
        reported, kernel = b[name] - a[name], proc1[name] - proc0[name]
        assert abs(reported - kernel) <= 0.1 + 0.25 * kernel, (name, reported, kernel)
    assert b["loop"] - a["loop"] > 0.0  # the window judged something: the loop ran on a core


def test_with_the_monitor_in_its_process_its_halves_are_their_cpu_there(tmp_path):
    overrides = {
        "mavlink": {"enabled": False},
        "telemetry": {"zenoh_enabled": False, "record": False},
        "control": {"load_monitor": True, "load_monitor_process": True},  # the packaged default
    }
    with RunningService(tmp_path, overrides, script_name="circle") as run:
        deadline = time.monotonic() + 60.0
        view = cpu_view(run)
        while (view.estimate_us is None or view.estimate_us.n < 20) and time.monotonic() < deadline:
            time.sleep(0.2)
            view = cpu_view(run)
        assert view.estimate_us is not None and view.test_us is not None, view  # at 50 Hz, from the process
        process_cpu_s = by_name(view)["loads_process"]
        for half in (view.estimate_us, view.test_us):
            assert half.n >= 20 and 0.0 < half.median_us <= half.p99_us <= half.max_us, half
            # each half is CPU of the monitor's process, in µs: never more than all of that process's CPU, and a
            # fraction of a 20 ms period (the halves cost 0.4-1 ms on the development machine)
            assert half.max_us / 1e6 <= process_cpu_s and half.median_us < 20_000.0, (half, process_cpu_s)
