"""Benchmarks: `python3 -m tests.bench.run [--quick] [--json FILE]` (from the repository root) prints one JSON object.

Run with any Python 3 from a fresh clone: it sets itself up as ./test does (the project's virtual
environment and the Debian tools of the vcan harness) and re-runs itself in that environment.

Kernel costs in-process; the simulator's real-time factor; the loop over vcan against `tvc sim` in its own
process at 200 Hz, 500 Hz and 1 kHz (period error, late ticks, driver CPU, bus load), the setpoint → bus
latency, and the loop with telemetry on and off. Where the kernel has no CAN the vcan part runs inside
the user-mode Linux guest of the test harness (one CPU, no vDSO), and the JSON says so.
`--service` runs only the in-process service's section (tests/bench/service.py: late ticks and topic rates with
the Zenoh router up and killed). `--service-cpu` runs only the running service's CPU per thread (tests/bench/service_cpu.py:
`tvc run --with-sim` in its own process, the load monitor off and on, read from /proc; the loop's CPU per tick beside
the kernels' figures; and tests/bench/host_idle.py: the same code's CPU back to back and after the loop's idle sleep).
`--live` runs only the live view's section: the loop's p99 period error with two Foxglove clients
against the same run without them. `--mavlink-flood` runs only the MAVLink device under the fuzz at full speed
(tests/bench/mavlink_flood.py: the status and heartbeat gaps, datagrams and messages handled per second).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

from tests.support import ROOT


def in_project_venv() -> bool:
    return Path(sys.prefix).resolve() == (ROOT / ".venv").resolve()


def reexec_in_project_venv(module: str = "tests.bench.run") -> None:
    """Re-run ``python -m module`` with this process's arguments in the project's environment, set up as ./test does."""
    script = 'source "$0/bootstrap.sh" && debian_tools && cd "$0" && m=$1 && shift && exec python -m "$m" "$@"'
    os.execvp("bash", ["bash", "-c", script, str(ROOT), module, *sys.argv[1:]])


def stats_us(samples_ns: list[int]) -> dict:
    s = sorted(samples_ns)
    p99 = s[min(len(s) - 1, int(0.99 * len(s)))]
    return {"median_us": statistics.median(s) / 1e3, "p99_us": p99 / 1e3, "max_us": s[-1] / 1e3, "n": len(s)}


def timed(fn, n: int, clock=time.perf_counter_ns) -> list[int]:
    """``fn``'s time per call; a ``fn`` with a ``prepare`` attribute has it called, untimed, before each call."""
    prepare = getattr(fn, "prepare", None)
    out = []
    for _ in range(n):
        if prepare is not None:
            prepare()
        t = clock()
        fn()
        out.append(clock() - t)
    return out


def kernel_stats(fn, n: int) -> dict:
    """Wall-clock figures of ``fn`` and, beside them, its thread's CPU time per call (median and p99): on a
    shared machine the wall clock counts the time other processes held the core, the CPU time does not."""
    wall = stats_us(timed(fn, n))
    c = stats_us(timed(fn, n, time.thread_time_ns))
    return {**wall, "cpu_median_us": c["median_us"], "cpu_p99_us": c["p99_us"]}


def kernels(quick: bool) -> dict:
    from firmware_sim.sim import Frame
    from tests.support.rig import Rig
    from tvc.config import load_config
    from tvc.control.driver import StepInput
    from tvc.control.setpoint import Setpoint
    from tvc.control.tick import TickInput
    from tvc.mechanism.kinematics import Kinematics
    from tvc.tools.virtual_time import rx_frames

    cfg = load_config()
    kin = Kinematics(cfg.geometry)
    n = 2000 if quick else 20000
    vehicle = Path(tempfile.mkdtemp()) / "vehicle.toml"
    vehicle.write_text('[can]\nchannel = "can1"\n[control]\nrate_hz = 500.0\n[control.fault_actions]\nduct_fouling = "hold"\n')
    legs = kin.legs(0.1, 0.2)
    guess = kin.forward(kin.legs(0.099, 0.2)).leg_angles_rad

    def make_tick(load_feedforward: bool, alpha_deg: float, beta_deg: float):
        rig = Rig(control={"load_feedforward": load_feedforward}).active()
        rig.run(1.0, rig.angle(alpha_deg, beta_deg))  # at rest where the tick is asked to hold: the legs follow
        fb, hb = rig.bus.snapshot()
        core, bus = rig.core, rig.bus
        t = [rig.now_ns]
        mode = rig.mailbox.latest().mode
        inp: list[TickInput] = []

        def prepare():
            """The tick's input, as the adapters hand it over: the CAN reader builds the records as frames arrive."""
            t[0] += rig.period_ns
            # readings that flicker by one resolution step, as a real sensor's: frozen ones are a stuck sensor
            # (before this, the tick measured was the disabled one after that fault)
            flicker = 0.001 * ((t[0] // rig.period_ns) % 2)
            fresh = tuple(replace(f, stamp_ns=t[0], frame_ns=t[0], length_mm=f.length_mm + flicker) for f in fb)
            beat = tuple(replace(h, stamp_ns=t[0]) for h in hb)
            sp = Setpoint(mode, t[0], "bench", math.radians(alpha_deg), math.radians(beta_deg))
            inp[:] = [TickInput(t[0], rig.period_ns, fresh, beat, sp, gains=bus.gains())]

        def tick():
            bus.frames_for(core.tick(inp[0]))

        tick.prepare = prepare  # type: ignore[attr-defined]
        tick.core = core  # type: ignore[attr-defined]
        return tick

    def make_step(load_feedforward: bool, alpha_deg: float, beta_deg: float):
        """``Driver.step`` as the service calls it, the simulator closing the loop untimed: the frames received since
        the last step (decoded and ingested in the step), the tick, the frames to send."""
        rig = Rig(control={"load_feedforward": load_feedforward}).active()
        rig.run(1.0, rig.angle(alpha_deg, beta_deg))
        loop, driver = rig.loop, rig.driver
        mode = rig.mailbox.latest().mode
        inp: list[StepInput] = []
        sent: list[tuple[tuple[int, bytes], ...]] = [()]

        def prepare():
            for aid, data in sent[0]:
                loop.sim.receive(Frame(aid, data))
            loop.now_ns += loop.period_ns
            t = loop.now_ns
            sp = Setpoint(mode, t, "bench", math.radians(alpha_deg), math.radians(beta_deg))
            inp[:] = [StepInput(t, loop.period_ns, rx_frames(loop.sim.advance(t), t), sp)]

        def step():
            sent[0] = driver.step(inp[0]).frames

        step.prepare = prepare  # type: ignore[attr-defined]
        step.core = driver.core  # type: ignore[attr-defined]
        return step

    edge = (20.0 * math.cos(1.0), 20.0 * math.sin(1.0))
    inside, outside = make_tick(False, 8.0, 4.0), make_tick(False, *edge)
    inside_ff, outside_ff = make_tick(True, 8.0, 4.0), make_tick(True, *edge)
    step, step_ff = make_step(False, 8.0, 4.0), make_step(True, 8.0, 4.0)
    for f in (lambda: kin.inverse(0.1, 0.2), inside, outside, inside_ff, outside_ff, step, step_ff):
        timed(f, 200)
    for f in (inside, outside, inside_ff, outside_ff, step, step_ff):
        assert f.core.state.value == "active", (f.core.state, f.core.faults)  # the tick measured is the tracking one
    return {
        "load_monitor": load_monitor(quick),
        "ik": kernel_stats(lambda: kin.inverse(0.1, 0.2), n),
        "fk_warm": kernel_stats(lambda: kin.forward(legs, guess), n),
        "fk_cold": kernel_stats(lambda: kin.forward(legs), n // 4),
        "controller_tick_no_io": kernel_stats(inside, n // 4),
        "controller_tick_no_io_clamped": kernel_stats(outside, n // 4),
        "controller_tick_no_io_feedforward": kernel_stats(inside_ff, n // 4),
        "controller_tick_no_io_feedforward_clamped": kernel_stats(outside_ff, n // 4),
        "driver_step": kernel_stats(step, n // 4),
        "driver_step_feedforward": kernel_stats(step_ff, n // 4),
        "load_config": kernel_stats(lambda: load_config(vehicle), n // 20),
        "conditions": "in-process, warm; the tick is ControlCore.tick (FK, health, limiter, PID, IK) plus the GroupTarget "
        "encode, with a setpoint inside the reachable set (8°, 4°) and one clamped to its boundary (20° at φ = 1 rad); "
        "without (control.load_feedforward = false) and with the load feedforward (its table lookup and the limiter's peek); "
        "the input records are built, untimed, before each call (the CAN reader builds them as frames arrive); "
        "driver_step is the whole step the service calls (Driver.step: the received frames decoded and ingested, the "
        "tick, the frames to send) at (8°, 4°), the simulator closing the loop untimed; load_config reads and validates "
        "a four-key vehicle file over the declared defaults",
    }


def load_monitor(quick: bool) -> dict:
    """The load monitor's two halves (``LoadMonitor.step``), which the service runs after the tick, in its slack, one
    a tick at 50 Hz: the estimate (the model's terms) and the detector's test (and the record). The rig flies the
    paper circle with duct loads and thrust 200 N, the monitor on."""
    from tests.support.response import duct_rig
    from tvc.control.setpoint import Setpoint, SetpointMode, paper_circle

    rig = duct_rig(monitor=True).active()
    monitor = rig.monitor
    halves: dict[str, list[int]] = {"estimate": [], "test": []}
    step = monitor.step

    def timed_step():
        kind = "estimate" if monitor.due else "test"
        t = time.perf_counter_ns()
        out = step()
        halves[kind].append(time.perf_counter_ns() - t)
        return out

    monitor.step = timed_step
    rig.run(4.0 if quick else 20.0, lambda t: Setpoint(SetpointMode.ANGLE, 0, "bench", *paper_circle(t)))
    return {
        **{k: stats_us(v) for k, v in halves.items()},
        "conditions": "in-process, the paper circle with duct loads at 2.5 m/s; each half runs after a tick, in the loop's "
        "slack, when at least 2 ms are left before the next deadline (not in the tick's figures)",
    }


def simulator(quick: bool) -> dict:
    from firmware_sim.offline import run_offline
    from tvc.config import load_config

    r = run_offline(load_config(), 3.0 if quick else 20.0)
    return {
        "real_time_factor": r.real_time_factor,
        "physics_rate_hz": r.physics_rate_hz,
        "sim_s": r.sim_duration_s,
        "conditions": "as fast as possible, 1 kHz physics, model terms at 50 Hz, the paper's circle",
    }


FRAME_BITS = {n: 47 + 8 * n + (34 + 8 * n - 1) // 4 for n in range(9)}  # classical CAN, 11-bit id, worst-case stuffing


def loop_over_vcan(channel: str, rate_hz: float, seconds: float, telemetry: bool, warm_s: float, protocol: str = "dbc") -> dict:
    """The driver's loop in this process on socketcan, `tvc sim` in its own, candump in a third counting the bus;
    ``protocol`` "cia402": the drives booted over SDO first (in ``build``), then CSP with the SYNC at the rate."""
    from tvc.config import load_config
    from tvc.io.log import EventLog
    from tvc.service.app import build
    from tvc.tools.demo_flight import script

    sim = subprocess.Popen(
        [sys.executable, "-m", "tvc", "sim", "--interface", "socketcan", "--channel", channel, "--protocol", protocol],
        stderr=subprocess.DEVNULL,
    )
    time.sleep(warm_s)
    tmp = Path(f"/tmp/tvc-bench-{os.getpid()}")
    cfg = load_config(
        overrides={
            "control": {"rate_hz": rate_hz},
            "mavlink": {"enabled": False},
            "telemetry": {"record": telemetry, "zenoh_enabled": telemetry, "record_dir": str(tmp)},
            "actuators": {"protocol": protocol},
        }
    )
    built = build(
        cfg, interface="socketcan", channel=channel, script=script("circle"), log=EventLog("tvc", open(os.devnull, "w"))
    )
    periods: list[int] = []
    built.service.add_sink(lambda now, status, events: periods.append(int(status.loop.last_period_ms * 1e6)))
    counts: dict[int, int] = {}
    t = threading.Thread(target=built.service.run, kwargs={"duration_s": seconds + warm_s}, daemon=True)
    t.start()
    time.sleep(warm_s)
    periods.clear()
    # the bus is counted by candump in its own process: a listener thread here would share the driver's GIL
    dump_path = tmp.with_suffix(".candump")
    dump = subprocess.Popen(["candump", "-L", channel], stdout=dump_path.open("w"))
    cpu0, wall0 = time.process_time(), time.monotonic()
    late0 = built.service.stats.late_ticks
    ticks0 = built.service.stats.ticks
    time.sleep(seconds)
    cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
    late = built.service.stats.late_ticks - late0
    ticks = built.service.stats.ticks - ticks0
    dump.terminate()
    dump.wait(5)
    t.join(15)
    built.close()
    for line in dump_path.read_text().splitlines():
        n = len(line.split("#", 1)[1]) // 2 if "#" in line else 0
        counts[n] = counts.get(n, 0) + 1
    dump_path.unlink()
    sim.terminate()
    sim.wait(10)
    period_ns = 1e9 / rate_hz
    err = [abs(p - period_ns) for p in periods[:ticks]]
    bits = sum(FRAME_BITS[n] * c for n, c in counts.items()) / seconds
    s = sorted(err)
    return {
        "protocol": protocol,
        "rate_hz": rate_hz,
        "telemetry": telemetry,
        "seconds": seconds,
        "ticks": ticks,
        "late_ticks": late,
        "late_fraction": late / ticks if ticks else None,
        "period_error_ms": {"p50": s[len(s) // 2] / 1e6, "p99": s[int(0.99 * (len(s) - 1))] / 1e6, "max": s[-1] / 1e6},
        "driver_cpu_fraction_of_a_core": cpu,
        "bus_frames_per_s": sum(counts.values()) / seconds,
        "bus_load": {"1Mbit": bits / 1e6, "500kbit": bits / 5e5},
    }


def latency(channel: str, seconds: float, protocol: str = "dbc") -> dict:
    """MAVLink setpoint sent → first GroupTarget on the bus that moves towards it (both stamped by time.time).

    The limiter is opened wide for this run (1000°/s, 100000°/s²) so that the first tick that has the new
    setpoint moves the legs by a leg-speed step (0.4 mm), far above the few µm the PID's correction of the
    sensor noise moves them from tick to tick: the figure is the pipeline's latency, not the ramp's."""
    import tempfile

    import can

    from tvc.config import load_config
    from tvc.io.mavlink.shim import mavlink2_connection
    from tvc.mechanism.gimbal_map import GimbalMap
    from tvc.mechanism.kinematics import Kinematics
    from tvc.mechanism.spatial import quaternion_from_euler
    from tvc.protocol.codec import Codec, GroupTarget

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    wide = Path(tempfile.mkdtemp()) / "wide.toml"
    wide.write_text("[control]\ntilt_rate_max_deg_s = 1000.0\ntilt_accel_max_deg_s2 = 100000.0\n")
    cfg = load_config(wide)
    codec, kin, mount = Codec.from_file(), Kinematics(cfg.geometry), GimbalMap(cfg.mavlink.mount_rpy_deg)
    home = kin.legs(0.0, 0.0)
    cia = protocol == "cia402"
    sim = subprocess.Popen(
        [sys.executable, "-m", "tvc", "sim", "--interface", "socketcan", "--channel", channel, "--protocol", protocol],
        stderr=subprocess.DEVNULL,
    )
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tvc",
            "run",
            "--interface",
            "socketcan",
            "--channel",
            channel,
            "--config",
            str(wide),
            "--mavlink",
            f"udpin:127.0.0.1:{port}",
            "--protocol",
            protocol,
        ],
        stderr=subprocess.DEVNULL,
        cwd="/tmp",
    )
    ap = mavlink2_connection(f"udpout:127.0.0.1:{port}", 1, 1)
    # the DBC's GroupTarget (0x003), or CiA 402's RPDO1 of the three drives (0x201-0x203: controlword, target)
    watched = {"can_id": 0x200, "can_mask": 0x7FC} if cia else {"can_id": 0x003, "can_mask": 0x7FF}
    bus = can.Bus(interface="socketcan", channel=channel, can_filters=[watched])
    scale = cfg.actuators.cia402

    def lengths(m: can.Message, last: list[float]) -> list[float] | None:
        """The targets a frame carries (CiA 402: one leg's, the others' kept from earlier frames)."""
        if not cia:
            msg = codec.decode(m.arbitration_id, bytes(m.data))
            return list(msg.lengths_mm) if isinstance(msg, GroupTarget) else None
        leg = m.arbitration_id - 0x201
        if not 0 <= leg <= 2 or len(m.data) != 6:
            return None
        cw, target = struct.unpack("<Hi", bytes(m.data))
        if cw & 0x0F != 0x0F:
            return None
        out = list(last)
        out[leg] = scale.offset_mm[leg] + scale.direction[leg] * target / scale.increments_per_mm[leg]
        return out

    nan = math.nan
    samples, missed = [], 0
    try:
        deadline = time.time() + 40
        while time.time() < deadline:  # wait until the driver answers
            ap.mav.command_long_send(1, 154, 512, 0, 283, 0, 0, 0, 0, 0, 0)
            if ap.recv_match(type="GIMBAL_DEVICE_INFORMATION", blocking=True, timeout=1.0):
                break
        end = time.time() + seconds
        k = 0
        while time.time() < end:
            for _ in range(40):  # hold still: the targets settle
                ap.mav.gimbal_device_set_attitude_send(1, 154, 0, [1.0, 0.0, 0.0, 0.0], nan, nan, nan)
                time.sleep(0.025)
            while bus.recv(timeout=0.0) is not None:
                pass
            ref_mm: list[float] | None = list(home)
            for _ in range(3 if cia else 1):  # one RPDO per drive
                ref = bus.recv(timeout=0.1)
                ref_mm = None if ref is None or ref_mm is None else lengths(ref, ref_mm)
            if ref_mm is None:
                missed += 1
                continue
            k += 1
            pitch = math.radians(5.0 if k % 2 else -5.0)
            towards = [b - a for a, b in zip(home, kin.legs(*mount.tilt_for(pitch, 0.0)))]
            q = list(quaternion_from_euler(0.0, pitch, 0.0))
            sent = time.time()
            ap.mav.gimbal_device_set_attitude_send(1, 154, 0, q, nan, nan, nan)
            while True:
                m = bus.recv(timeout=0.5)
                if m is None:
                    missed += 1
                    break
                now_mm = lengths(m, ref_mm)
                if now_mm is None or m.timestamp < sent:
                    continue
                moved = [b - a for a, b in zip(ref_mm, now_mm)]
                if max(abs(x) for x in moved) > 0.05 and sum(x * t for x, t in zip(moved, towards)) > 0:
                    samples.append(int((m.timestamp - sent) * 1e9))
                    break
    finally:
        run.terminate()
        run.wait(15)
        sim.terminate()
        sim.wait(10)
        bus.shutdown()
        ap.close()
    return {
        "setpoint_to_bus": stats_us(samples) if samples else None,
        "samples": len(samples),
        "missed": missed,
        "rate_hz": cfg.control.rate_hz,
        "protocol": protocol,
        "conditions": "pymavlink sender and python-can listener in one process, time.time() on both ends; "
        "the first GroupTarget whose lengths move more than 0.05 mm towards the new setpoint; "
        "limiter opened wide (1000 deg/s, 100000 deg/s2)",
    }


def live_view(quick: bool) -> dict:
    """The loop's period error with the live view serving two clients, against the same run without clients.

    One service (200 Hz, simulated actuators in this process, recording and the live view on); phases
    without and with two clients (tests/js/live_client.mjs in their own processes, subscribed to every
    channel and reading all of it, decoding nothing) alternate twice, and each kind's period errors are pooled.
    """
    from tests.support import node
    from tvc.config import load_config
    from tvc.io.log import EventLog
    from tvc.service.app import build
    from tvc.tools.demo_flight import script

    checks = node.install()
    if checks.unavailable:
        return {"skipped": checks.unavailable}
    phase_s, warm_s = (4.0, 2.0) if quick else (15.0, 3.0)
    tmp = Path(f"/tmp/tvc-bench-live-{os.getpid()}")
    cfg = load_config(
        overrides={
            "mavlink": {"enabled": False},
            "telemetry": {"zenoh_enabled": False, "record_dir": str(tmp), "foxglove": "127.0.0.1:0"},
        }
    )
    built = build(cfg, with_sim=True, script=script("circle"), log=EventLog("tvc", open(os.devnull, "w")))
    live = built.foxglove
    assert live is not None
    periods: list[int] = []
    built.service.add_sink(lambda now, status, events: periods.append(int(status.loop.last_period_ms * 1e6)))
    t = threading.Thread(target=built.service.run, kwargs={"duration_s": warm_s + 4 * phase_s + 10}, daemon=True)
    t.start()
    time.sleep(warm_s)
    pooled: dict[bool, list[int]] = {False: [], True: []}
    late: dict[bool, int] = {False: 0, True: 0}
    received: list[dict] = []
    for with_clients in (False, True, False, True):
        clients = []
        if with_clients:
            url = f"ws://127.0.0.1:{live.port}"
            clients = [checks.popen("live_client.mjs", "count", url, str(phase_s + 1.0)) for _ in range(2)]
            time.sleep(1.0)  # connected and subscribed: measure from here
        start, late0 = len(periods), built.service.stats.late_ticks
        time.sleep(phase_s - (0.5 if with_clients else 0.0))
        pooled[with_clients] += periods[start:]
        late[with_clients] += built.service.stats.late_ticks - late0
        for c in clients:
            out, _ = c.communicate(timeout=30)
            chans = json.loads(out)["channels"]
            received.append({topic: ch["received"] for topic, ch in chans.items()})
    built.service.requests.stop()
    t.join(15)
    built.close()
    for f in tmp.glob("*.mcap"):
        f.unlink()
    period_ns = 1e9 / cfg.control.rate_hz

    def p99_ms(samples: list[int]) -> float:
        err = sorted(abs(p - period_ns) for p in samples)
        return err[int(0.99 * (len(err) - 1))] / 1e6

    off, on = p99_ms(pooled[False]), p99_ms(pooled[True])
    ratio = on / max(off, 1e-9)
    return {
        "conditions": f"200 Hz, simulated actuators in-process, recording on; 2 x {phase_s:g} s without and with 2 clients",
        "ticks": {"without_clients": len(pooled[False]), "with_clients": len(pooled[True])},
        "late_ticks": {"without_clients": late[False], "with_clients": late[True]},
        "p99_period_error_ms_without_clients": off,
        "p99_period_error_ms_with_two_clients": on,
        "ratio": ratio,
        "within_20_percent": ratio <= 1.2,
        "messages_per_client": received,
        "io": asdict(live.snapshot()),
    }


def vcan_part(channel: str, quick: bool) -> dict:
    secs, warm = (3.0, 1.5) if quick else (60.0, 3.0)
    out = {"loops": [loop_over_vcan(channel, r, secs, False, warm) for r in (200.0, 500.0, 1000.0)]}
    on = loop_over_vcan(channel, 200.0, secs, True, warm)
    off = out["loops"][0]
    out["telemetry_on_vs_off"] = {
        "p99_period_error_ms_on": on["period_error_ms"]["p99"],
        "p99_period_error_ms_off": off["period_error_ms"]["p99"],
        "ratio": on["period_error_ms"]["p99"] / max(off["period_error_ms"]["p99"], 1e-9),
    }
    out["latency"] = latency(channel, 3.0 if quick else 20.0)
    return out


def cia402_part(channel: str, quick: bool) -> dict:
    """The CiA 402 loop beside the DBC one at 200 and 500 Hz (bus load, late ticks, period error), and the
    setpoint → bus latency of both (CiA 402: the first RPDO target that moves towards the new setpoint)."""
    secs, warm = (3.0, 2.5) if quick else (30.0, 3.0)
    loops = [loop_over_vcan(channel, r, secs, False, warm, p) for r in (200.0, 500.0) for p in ("dbc", "cia402")]
    lat = {p: latency(channel, 3.0 if quick else 15.0, p) for p in ("dbc", "cia402")}
    return {"loops": loops, "latency": lat}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="shorter runs (about a minute)")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--vcan-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--live", action="store_true", help="only the live view's section (loop with two Foxglove clients)")
    ap.add_argument("--kernels", action="store_true", help="only the kernels' section (IK, FK, the tick)")
    ap.add_argument("--service", action="store_true", help="only the in-process service's section (late ticks, rates)")
    ap.add_argument("--service-cpu", action="store_true", help="only the running service's CPU per thread")
    ap.add_argument("--cia402", action="store_true", help="only the CiA 402 loop beside the DBC one, over vcan")
    ap.add_argument("--mavlink-flood", action="store_true", help="only the MAVLink device under a full-speed fuzz flood")
    args = ap.parse_args()
    if not in_project_venv():
        reexec_in_project_venv()
    from tests.bench.host_idle import host_idle
    from tests.bench.mavlink_flood import flood
    from tests.bench.service import service
    from tests.bench.service_cpu import service_cpu

    def service_cpu_here() -> dict:
        """The running service's CPU per thread, and what this host charges the same code after an idle sleep."""
        return {**service_cpu(ROOT, cpu_s), "host_idle": host_idle(args.quick)}

    cpu_s = 5.0 if args.quick else 15.0
    flood_s = 5.0 if args.quick else 10.0
    if args.live or args.kernels or args.service or args.service_cpu or args.mavlink_flood:
        if args.live:
            section = {"live_view": live_view(args.quick)}
        elif args.kernels:
            section = {"kernels": kernels(args.quick)}
        elif args.service_cpu:
            section = {"service_cpu": service_cpu_here()}
        elif args.mavlink_flood:
            section = {"mavlink_flood": flood(flood_s)}
        else:
            section = {"service": service(3.0 if args.quick else 10.0)}
        text = json.dumps({"date": time.strftime("%Y-%m-%d"), "quick": args.quick, **section}, indent=1)
        print(text)
        if args.json:
            args.json.write_text(text)
        return 0
    from tests.support import vcan_harness

    if args.vcan_only:  # inside the guest
        part = cia402_part if args.cia402 else vcan_part
        print(json.dumps(part(os.environ[vcan_harness.CHANNEL_ENV], args.quick)))
        return 0
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "quick": args.quick,
    }
    if not args.cia402:
        result["kernels"] = kernels(args.quick)
        result["simulator"] = simulator(args.quick)
        result["service"] = service(3.0 if args.quick else 10.0)
        result["service_cpu"] = service_cpu_here()
        result["mavlink_flood"] = flood(flood_s)
    route = vcan_harness.choose_route(log=lambda s: print(s, file=sys.stderr))
    result["route"] = route.description
    if route.kind == "native":
        result["vcan"] = (cia402_part if args.cia402 else vcan_part)(route.channel, args.quick)  # type: ignore[arg-type]
    elif route.kind == "guest":
        venv_bin = Path(sys.executable).parent
        env = {
            "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
            "HOME": os.environ.get("HOME", "/root"),
            vcan_harness.CHANNEL_ENV: "vcan0",
            vcan_harness.ROUTE_ENV: route.description,
            **({"PYTHONPATH": os.environ["PYTHONPATH"]} if "PYTHONPATH" in os.environ else {}),  # as the vcan tests
        }
        cmd = [sys.executable, "-m", "tests.bench.run", "--vcan-only"] + (["--quick"] if args.quick else [])
        cmd += ["--cia402"] if args.cia402 else []
        res = vcan_harness.run_in_guest(route.uml, cmd, ROOT, env, 1800)  # type: ignore[arg-type]
        line = next((ln for ln in reversed(res.output.splitlines()) if ln.startswith("{")), None)
        result["vcan"] = json.loads(line) if line else {"error": res.output[-2000:]}
    else:
        result["vcan"] = {"skipped": route.description}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
