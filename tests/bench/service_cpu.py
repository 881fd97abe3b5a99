"""The running service's CPU per thread: `tvc run --with-sim --script circle` in its own process, read from outside.

`python3 -m tests.bench.run --service-cpu` (also part of the whole run; `tests.bench.against` runs it for two trees).
The packaged configuration: MAVLink on (UDP), Zenoh on (peer), MCAP recording on, 200 Hz; the load monitor off and
on (a configuration file laid over the packaged one). The service is started through a launcher that gives each
Python thread its name in the kernel (``/proc/PID/task/TID/comm``), so the threads are told apart from outside
for any tree: ``/proc/PID/task/*/stat`` is read 3 s after the loop's "started" event (the load monitor's process,
with ``control.load_monitor_process``, has imported its modules by then) and again ``seconds`` later, when the service
is stopped (SIGINT). The loop is the process's main thread; the simulator's thread (``firmware_sim``) is reported apart
and left out of the driver's total; the load monitor's process (``loads_process``) is the driver's. The loop's CPU per
tick is its thread's CPU over the window divided by the window's ticks: the run's tick rate (its "stopped" event's
ticks over the time from "started" to "stopped") times the window. A tree that reports its own CPU
(``tvc run --json``'s ``cpu``) has that printed beside it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SIM_THREAD = "firmware_sim"
CLK_TCK = os.sysconf("SC_CLK_TCK")

LAUNCHER = r"""
import runpy, sys, threading
root = sys.argv.pop(1)
sys.path[:0] = [f"{root}/src", root]
inner = threading.Thread._bootstrap_inner
def named(self):
    try:
        with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w") as f:
            f.write(self.name.replace("Thread-", "T")[:15])
    except OSError:
        pass
    inner(self)
threading.Thread._bootstrap_inner = named
sys.argv[0] = "tvc"
import tvc
assert tvc.__file__.startswith(root), tvc.__file__
runpy.run_module("tvc", run_name="__main__", alter_sys=True)
"""


def task_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """Every thread of the process: (name, user + system CPU in s), by thread id."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[int(task.name)] = (name, (int(fields[11]) + int(fields[12])) / CLK_TCK)
    return out


def children(pid: int) -> list[int]:
    """The process's child processes (the load monitor's, with ``control.load_monitor_process``)."""
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                stat = (proc / "stat").read_text()
            except OSError:
                continue
            if int(stat[stat.rindex(")") + 2 :].split()[1]) == pid:
                out.append(int(proc.name))
    return out


def process_cpu(pids: list[int]) -> float:
    """The CPU (s) of every thread of these processes."""
    total = 0.0
    for pid in pids:
        try:
            total += sum(cpu for _, cpu in task_cpu(pid).values())
        except OSError:
            continue
    return total


def run_service(root: Path, seconds: float, load_monitor: bool | None, control: dict[str, object] | None = None) -> dict:
    """One run of ``root``'s `tvc run --with-sim --script circle` (``load_monitor`` None: the tree's own default;
    ``control``: more ``[control]`` keys, e.g. ``rate_hz``)."""
    with tempfile.TemporaryDirectory(prefix="tvc-bench-cpu-") as tmp:
        args = ["--with-sim", "--script", "circle", "--record-dir", f"{tmp}/rec", "--duration-s", str(seconds + 60.0)]
        keys = dict(control or {})
        if load_monitor is not None:
            keys["load_monitor"] = load_monitor
        if keys:
            overlay = Path(tmp) / "bench.toml"
            lines = [f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in keys.items()]
            overlay.write_text("[control]\n" + "\n".join(lines) + "\n")
            args = ["--config", str(overlay), *args]
        cmd = [sys.executable, "-c", LAUNCHER, str(root), "run", *args, "--json"]
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        p = subprocess.Popen(cmd, cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started = threading.Event()
        lines: list[str] = []
        stopped: list[dict] = []
        begun: list[dict] = []

        def read_log() -> None:
            assert p.stderr is not None
            for line in p.stderr:
                lines.append(line)
                if '"event": "started"' in line:
                    begun.append(json.loads(line))
                    started.set()
                elif '"event": "stopped"' in line:
                    stopped.append(json.loads(line))

        reader = threading.Thread(target=read_log, daemon=True)
        reader.start()
        try:
            if not started.wait(120.0):
                raise RuntimeError(f"{root}: the service did not start:\n{''.join(lines)[-3000:]}")
            time.sleep(3.0)  # the load monitor's process imports its modules
            kids = children(p.pid)
            before, t0, kids0 = task_cpu(p.pid), time.monotonic(), process_cpu(kids)
            time.sleep(seconds)
            after, t1, kids1 = task_cpu(p.pid), time.monotonic(), process_cpu(kids)
        finally:
            p.send_signal(2)  # SIGINT: a clean stop, then the --json summary
            assert p.stdout is not None
            out = p.stdout.read()  # stderr is the reader's
            p.wait(60)
        reader.join(10)
    if not stopped:
        raise RuntimeError(f"{root}: no stopped event:\n{''.join(lines)[-3000:]}")
    window = t1 - t0
    # the ticks in the window: the run's tick rate (its ticks over its start to its stop, both logged) times the window
    ticks_run = int(stopped[-1]["ticks"])
    run_s = float(stopped[-1]["t_mono_s"]) - float(begun[0]["t_mono_s"])
    ticks = round(ticks_run * window / run_s) if run_s > 0 else ticks_run
    threads: dict[str, float] = {}
    loop_s = sim_s = 0.0
    for tid, (name, cpu) in after.items():
        used = cpu - before.get(tid, (name, 0.0))[1]
        if tid == p.pid:
            loop_s = used
            name = "loop"
        elif name == SIM_THREAD:
            sim_s += used
        threads[name] = threads.get(name, 0.0) + used
    if kids:
        threads["loads_process"] = kids1 - kids0  # the load monitor's own process: the driver's, not the loop's
    total = sum(threads.values())
    summary = next((json.loads(ln) for ln in reversed(out.splitlines()) if ln.startswith("{")), {})
    result = {
        "load_monitor": load_monitor,
        **({"control": control} if control else {}),
        "window_s": round(window, 2),
        "loop_cpu_per_tick_us": round(loop_s * 1e6 / max(ticks, 1), 1),
        "loop_share": round(loop_s / window, 4),
        "driver_share": round((total - sim_s) / window, 4),
        "simulator_share": round(sim_s / window, 4),
        "threads_share": {k: round(v / window, 4) for k, v in sorted(threads.items()) if v > 0.0},
        "ticks": ticks_run,
        "late_ticks": stopped[-1].get("late_ticks"),
        "late_share": round(int(stopped[-1].get("late_ticks", 0)) / max(ticks_run, 1), 4),
    }
    cpu = summary.get("cpu")
    if cpu:  # the tree reports itself (the last ~1 s of its run and its last 1000 ticks)
        result["self_reported"] = {
            "tick_us": cpu["tick_us"],
            "mean_tick_us": cpu["mean_tick_us"],
            "estimate_us": cpu.get("estimate_us"),
            "test_us": cpu.get("test_us"),
            "driver_share": cpu["driver_share"],
            "simulator_share": cpu.get("simulator_share"),
        }
    return result


def service_cpu(root: Path, seconds: float) -> dict:
    """The load monitor off, then on."""
    runs = [run_service(root, seconds, monitor) for monitor in (False, True)]
    return {
        "runs": runs,
        "goals": {"loop_cpu_per_tick_us_median": 250.0, "driver_share": 0.10},
        "conditions": "tvc run --with-sim --script circle, the packaged configuration (MAVLink UDP, Zenoh peer, MCAP "
        "recording, 200 Hz), the load monitor off then on; per thread from /proc/PID/task/*/stat over the window (10 ms "
        "ticks), the simulator's thread left out of the driver's share; self_reported: the service's own figures",
    }
