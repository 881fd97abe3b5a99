"""`tvc run --protocol cia402` against `tvc sim --protocol cia402`, separate processes on vcan, the bus recorded by
candump and decoded by tests/support/canopen_decode.py (not python canopen): the boot's NMT and SDO sequence,
CSP's SYNC at 200 Hz, the controlword walk 0x06/0x07/0x0F, the targets inside the software limits written at
boot, and quick stop on e-stop (SIGUSR1).

candump is the lowest-priority process in the guest's one CPU and falls behind the bus by up to seconds: it gets a
32 MiB socket buffer (``-r``), reports what its socket still drops (``-d``: SO_RXQ_OVFL), and is stopped only once it
has written a marker frame sent after the service and the simulator stopped. Before that (2026-12-22) it dropped
14-184 frames a run from its default buffer, and lost the backlog it held when stopped: the "5 % fewer SYNCs than
ticks" (docs/cia402.md)."""

import itertools
import json
import os
import signal
import socket
import statistics
import struct
import subprocess
import time

import pytest

from tests.support import canopen_decode as cd
from tests.support.processes import start_tvc as start
from tests.support.processes import stop_all, wait_for_line
from tvc.config import load_config

pytestmark = pytest.mark.vcan
FLY_S = 4.0
NODES = (1, 2, 3)
ENOUGH = 200  # targets to each drive in operation enabled before the e-stop
MARKER = "7FF#CAFE"  # after everything: an id no drive uses (the heartbeat of node 127), 2 bytes
CANDUMP_BUFFER = 32 << 20
RUN = ("run", "--protocol", "cia402", "--interface", "socketcan", "--script", "circle", "--no-mavlink")


def tail(path, lines=40):
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


def enabled_targets(log, node: int) -> int:
    return sum(1 for _, cw, _ in cd.rpdo1(cd.read_log(log.read_text()), node) if cw == 0x0F)


def all_enabled_now(log) -> bool:
    """Each drive's latest TPDO says operation enabled (a starved guest's drives can be held by a fault for a while)."""
    frames = cd.read_log(log.read_text())
    latest = [cd.tpdo1(frames, n)[-1:] for n in NODES]
    return all(last and cd.power_state(last[0][1]) == "operation enabled" for last in latest)


def take_notes(sock, notes: list[str], until, timeout_s: float) -> bool:
    """Take the service's notifications (a non-blocking socket) until ``until(notes)`` (true) or ``timeout_s`` passed."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            notes.append(sock.recv(1000).decode())
            continue
        except BlockingIOError:
            pass
        if until(notes):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.02)


def wait_active(sock, notes: list[str], timeout_s: float) -> bool:
    return take_notes(sock, notes, lambda n: bool(n) and n[-1].startswith("STATUS=active"), timeout_s)


def drained_dump(vcan, dump, log, timeout_s: float = 60.0) -> None:
    """Send the marker, wait until candump has written it (everything sent before it is then in the log: one
    interface, one socket, in order), then stop candump."""
    subprocess.run(["cansend", vcan, MARKER], check=True, timeout=10)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and MARKER not in log.read_text():
        time.sleep(0.2)
    dump.terminate()
    dump.wait(10)


def dropped(text: str) -> int:
    """candump -d's total of the frames its socket dropped (0 when it never reported any)."""
    totals = [int(ln.rsplit("total drops", 1)[1].strip(" )")) for ln in text.splitlines() if "DROPCOUNT" in ln]
    return max(totals, default=0)


def signed32(v: int) -> int:
    return v - (1 << 32) if v & 0x80000000 else v


def test_cia402_boot_csp_and_quick_stop_over_vcan(vcan, tmp_path, capsys):
    cfg = load_config()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(90)
    log = tmp_path / "candump.log"
    with log.open("w") as f:
        dump = subprocess.Popen(["candump", "-d", "-r", str(CANDUMP_BUFFER), "-L", vcan], stdout=f)
    sim = start(["sim", "--protocol", "cia402", "--interface", "socketcan", "--channel", vcan], tmp_path / "sim.log")
    run = None
    notes: list[str] = []
    try:
        wait_for_line(tmp_path / "sim.log", '"started"')
        # the RPDO's deadline (0x1400:05 from control.actuator_watchdog_ms, as test_run_vcan sets the DBC firmware's
        # watchdog): the circle runs along the reach's edge, and a stall of a starved guest's loop would otherwise
        # let a drive run to the last target, which the load feedforward leads by its offsets, past the stroke
        conf = tmp_path / "tvc.toml"
        # (SDO: a starved guest.) No Zenoh, recording or load monitor: this test is the bus's, and they would share the
        # guest's one CPU with the loop (its SYNC is the loop's tick)
        conf.write_text(
            "[control]\nactuator_watchdog_ms = 25\nload_monitor = false\n[actuators.cia402]\nsdo_timeout_s = 5.0\n"
            "[telemetry]\nzenoh_enabled = false\nrecord = false\n"
        )
        run = start(
            [*RUN, "--config", str(conf), "--channel", vcan],
            tmp_path / "run.log",
            env={**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")},
        )
        while not any("READY=1" in n for n in notes):
            notes.append(sock.recv(1000).decode())
        # fly until every drive has had ENOUGH targets in operation enabled (a starved guest's loop runs slow:
        # wait for the event, not a window), at least FLY_S
        t_end = time.monotonic() + 90.0
        time.sleep(FLY_S)
        while time.monotonic() < t_end and min(enabled_targets(log, n) for n in NODES) < ENOUGH:
            time.sleep(0.5)
        # the e-stop is judged on drives in operation enabled: sent once all three are (waiting for the event)
        while time.monotonic() < t_end and not all_enabled_now(log):
            time.sleep(0.05)
        # candump runs behind the bus in a starved guest: the service's own word (its latest notification) decides
        sock.settimeout(0.0)
        wait_active(sock, notes, max(t_end - time.monotonic(), 0.0))
        estop_s = time.time()
        run.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        run.send_signal(signal.SIGTERM)
        rc = run.wait(cfg.control.stop_timeout_s + 15)
        assert rc == 0, f"tvc run exited {rc}; the end of its log:\n{tail(tmp_path / 'run.log')}"
        sim.terminate()
        sim.wait(10)
        drained_dump(vcan, dump, log)
    finally:
        stop_all(run, sim, dump)
        sock.close()
    text = log.read_text()
    assert MARKER in text, "candump did not drain the bus before it was stopped"
    assert dropped(text) == 0, f"candump's socket dropped {dropped(text)} frames (its buffer: {CANDUMP_BUFFER} bytes)"
    frames = cd.read_log(text)
    # the boot: NMT reset communication to all, SDO writes, then NMT start to each node; no SDO refused
    commands = cd.nmt(frames)
    assert commands[0][1:] == (0x82, 0), commands[:5]
    starts = {node: t for t, cmd, node in commands if cmd == 0x01}
    assert set(starts) == set(NODES), commands
    writes = cd.sdo_writes(frames)
    assert writes and all(commands[0][0] <= w.t_s <= starts[w.node] for w in writes)
    assert not cd.sdo_aborts(frames)
    c, lim = cfg.actuators.cia402, cfg.limits
    limits = {}
    for node in NODES:
        w = {(x.index, x.sub): x.value for x in writes if x.node == node}
        assert w[(0x6060, 0)] == 8  # CSP
        assert w[(0x1017, 0)] == c.heartbeat_producer_ms and w[(0x605A, 0)] == c.quick_stop_option_code
        assert w[(0x1400, 5)] == 25
        assert w[(0x1A00, 0)] == 3 and w[(0x1A00, 1)] == 0x60410010 and w[(0x1A00, 2)] == 0x60640020
        assert w[(0x1600, 0)] == 2 and w[(0x1600, 1)] == 0x60400010 and w[(0x1600, 2)] == 0x607A0020
        limits[node] = (signed32(w[(0x607D, 1)]), signed32(w[(0x607D, 2)]))
        assert limits[node] == (round((lim.stroke_min_mm - 1.0) * 1000), round((lim.stroke_max_mm + 1.0) * 1000))
    # the controlword walk, the targets, quick stop
    held_off: list[int] = []
    for node in NODES:
        pdos = cd.rpdo1(frames, node)
        walk = cd.changes([cw for _, cw, _ in pdos])
        assert walk[:4] == [0x00, 0x06, 0x07, 0x0F], walk
        enabled = [target for _, cw, target in pdos if cw == 0x0F]
        assert len(enabled) >= ENOUGH, [ln[:200] for ln in tail(tmp_path / "run.log", 400).splitlines() if '"fault"' in ln][:12]
        assert all(limits[node][0] <= t <= limits[node][1] for t in enabled)
        qs = [t for t, cw, _ in pdos if cw == 0x02]
        assert qs and qs[0] >= estop_s - 0.05 and qs[0] - estop_s <= 0.5, (qs[:1], estop_s)
        states = [(t, cd.power_state(sw)) for t, sw, _ in cd.tpdo1(frames, node)]
        assert any(s == "operation enabled" for _, s in states)
        after_qs = cd.changes([hash(s) for t, s in states if t > qs[0]])
        before_qs = [s for t, s in states if t < qs[0]][-1:]
        if before_qs != ["operation enabled"]:  # disabled by a fault of a starved guest's (out of stroke): stays off
            assert not any(s == "operation enabled" for t, s in states if t > qs[0]), (node, before_qs)
            held_off.append(node)
            continue
        assert any(s == "quick stop active" and t > qs[0] for t, s in states), (
            [s for t, s in states if t > qs[0]][:5],
            len(after_qs),
            tail(tmp_path / "run.log", 15),
        )
    assert len(held_off) < len(NODES), "no drive was in operation enabled at the e-stop"
    # the first quick stop reaches all three drives before the same SYNC (one tick)
    sync_t = cd.syncs(frames)
    first_qs = {node: next(t for t, cw, _ in cd.rpdo1(frames, node) if cw == 0x02) for node in NODES}
    lo, hi = min(first_qs.values()), max(first_qs.values())
    assert not [s for s in sync_t if lo < s < hi] and any(s >= hi for s in sync_t), (first_qs, sync_t[-5:])
    # CSP: the driver is the SYNC producer, one SYNC in every tick of its loop (Cia402Bus.frames_for, after the RPDOs).
    # The service's stopped event says what its loop did: the ticks, the time its resyncs skipped, the longest gap
    # between two ticks, the longest tick's work, the sends that failed
    events = [json.loads(ln) for ln in (tmp_path / "run.log").read_text().splitlines() if ln.startswith("{")]
    loop = next(e for e in events if e.get("event") == "stopped")
    period_s = 1.0 / cfg.control.rate_hz
    work_s, skipped_s, max_gap_s = loop["max_tick_work_ms"] / 1e3, loop["resync_skipped_ms"] / 1e3, loop["max_gap_ms"] / 1e3
    # every SYNC the loop made is on the bus: vcan has no queue to refuse it (qdisc noqueue) and candump lost none
    assert loop["can_send_errors"] == 0, loop
    assert len(sync_t) == loop["ticks"], (len(sync_t), loop)
    # the SYNCs keep the loop's schedule at 1/rate: from the first tick to the last the schedule advanced (ticks - 1)
    # periods plus its resyncs' skips, each tick woke 0-5 periods after its deadline (after 5: a resync) and sent its
    # SYNC within the tick's work; candump's clock (realtime) against the loop's (monotonic): 500 ppm
    span_s = sync_t[-1] - sync_t[0]
    net_period_s = (span_s - skipped_s) / (len(sync_t) - 1)
    tolerance_s = (5 * period_s + work_s + 1e-3 + 5e-4 * span_s) / (len(sync_t) - 1)
    gaps_s = [b - a for a, b in itertools.pairwise(sync_t)]
    flying = [t for t in sync_t if starts[3] + 1.0 <= t <= estop_s]
    periods_ms = sorted(1e3 * (b - a) for a, b in itertools.pairwise(flying))
    with capsys.disabled():
        print(
            f"\n[report] CiA 402 over vcan: {len(writes)} SDO writes; {len(sync_t)} SYNCs for {loop['ticks']} ticks "
            f"({loop['late_ticks']} late, {loop['resyncs']} resyncs skipping {skipped_s * 1e3:.0f} ms); the SYNC period "
            f"net of the resyncs {net_period_s * 1e3:.4f} ms (±{tolerance_s * 1e3:.4f}); while flying median "
            f"{statistics.median(periods_ms):.2f} ms, p05 {periods_ms[len(periods_ms) // 20]:.2f}, p95 "
            f"{periods_ms[int(0.95 * len(periods_ms))]:.2f}, longest gap {max(gaps_s) * 1e3:.1f} ms (the loop's "
            f"{max_gap_s * 1e3:.1f} ms); quick stop {1e3 * (min(first_qs.values()) - estop_s):.0f} ms after SIGUSR1 "
            f"(drives already off: {held_off})"
        )
    assert abs(net_period_s - period_s) <= tolerance_s, (net_period_s, tolerance_s, loop)
    # no SYNC gap is longer than the loop's longest gap plus a tick's work, and none is longer than 2 s (a loop
    # stalled that long is not flying: the drives' RPDO deadline and the heartbeat timeout hold it first)
    assert max(gaps_s) <= max_gap_s + work_s + 1e-3 and max(gaps_s) <= 2.0, (max(gaps_s), loop)
    # each cycle of the flight: an RPDO to each drive, then the SYNC (nothing was lost: every cycle complete)
    cycles, incomplete, doubled, seen = 0, 0, 0, []
    for f in frames:
        if f.t_s <= starts[3] or f.t_s > estop_s:
            continue
        if 0x201 <= f.can_id <= 0x203:
            seen.append(f.can_id - 0x200)
        elif f.can_id == 0x080:
            cycles += 1
            incomplete += set(seen) != set(NODES)
            doubled += len(seen) != len(set(seen))
            seen = []
    assert cycles > 100 and incomplete == doubled == 0, (cycles, incomplete, doubled)
    assert len(flying) > 100


def test_cia402_a_flood_of_foreign_frames_then_the_simulator_killed(vcan, tmp_path, capsys):
    """A cangen flood on an id no drive uses (0x7F0, a heartbeat of node 112) while flying: no fault but the silent
    a starved guest may cause, the service active after it; drive 2 reset (the simulator's reboot): re-booted over
    SDO and enabled again, silent meanwhile; then `tvc sim` killed with SIGKILL: the TPDOs stop, the driver holds
    (silent) within 2 s."""
    cfg = load_config()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(90)
    sim = start(["sim", "--protocol", "cia402", "--interface", "socketcan", "--channel", vcan], tmp_path / "sim.log")
    run = flood = None
    notes: list[str] = []
    try:
        wait_for_line(tmp_path / "sim.log", '"started"')
        # no script: the thruster at neutral, the legs mid-stroke (a starved guest's stalls on the circle along the
        # reach's edge let a drive run to the last target, past the stroke: test_run_vcan's note)
        run = start(
            [*(a for a in RUN if a not in ("--script", "circle")), "--channel", vcan, "--record-dir", str(tmp_path / "rec")],
            tmp_path / "run.log",
            env={**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")},
        )
        while not any("STATUS=active" in n for n in notes):
            notes.append(sock.recv(1000).decode())
        time.sleep(2.0)
        flood = subprocess.Popen(["cangen", vcan, "-I", "7F0", "-L", "1", "-D", "r", "-g", "1", "-n", "1000"])
        flood.wait(30)
        time.sleep(1.0)
        # the notifications so far (a starved guest's holds among them) are not the reset's: wait until the service
        # says it is active (after the flood, heard again), then reset drive 2 (the simulator's reboot, a SimFault
        # frame): the driver re-boots it over SDO and enables it again; active again, then kill
        sock.settimeout(0.0)
        active_after_flood = wait_active(sock, notes, 30.0)
        mark, reset_s = len(notes), time.monotonic()
        subprocess.run(["cansend", vcan, f"{2 << 5 | 0x1F:03X}#09{struct.pack('<f', 0.0).hex()}"], check=True, timeout=10)
        held_for_reset = take_notes(sock, notes, lambda n: any(x.startswith("STATUS=hold") for x in n[mark:]), 30.0)
        active_again = held_for_reset and wait_active(sock, notes, 30.0)
        active_again_s = time.monotonic() - reset_s
        active_before_kill = active_after_flood and active_again
        killed_s = time.monotonic()
        sim.kill()
        sim.wait(10)
        held = False
        sock.settimeout(0.5)
        while time.monotonic() < killed_s + 10.0 and not held:
            try:
                notes.append(sock.recv(1000).decode())
            except TimeoutError:
                continue
            held = "hold (silent" in notes[-1]
        held_after_s = time.monotonic() - killed_s
        run.send_signal(signal.SIGTERM)
        rc = run.wait(cfg.control.stop_timeout_s + 15)
        assert rc == 0, f"tvc run exited {rc}; the end of its log:\n{tail(tmp_path / 'run.log')}"
    finally:
        stop_all(run, sim, flood, kill=True)
        sock.close()
    events = [json.loads(line) for line in (tmp_path / "run.log").read_text().splitlines()]
    t0 = events[0]["t_mono_s"]
    reboots = [(e["event"], e["node"], e["elapsed_s"]) for e in events if e["event"].startswith("cia402_reboot")]
    faults = [(e["t_mono_s"], e["kind"], e.get("detail", "")) for e in events if e["event"] == "fault"]
    before_kill = [f for f in faults if f[0] < killed_s]
    after_kill = [f for f in faults if f[0] >= killed_s]
    with capsys.disabled():
        print(
            f"\n[report] CiA 402 over vcan: held {held_after_s:.2f} s after SIGKILL of tvc sim (first: "
            f"{after_kill[0][2] if after_kill else None}); {len(before_kill)} faults before it; drive 2 reset: "
            f"{reboots}, active again {active_again_s:.2f} s after the SimFault"
        )
    # the reset drive re-booted (configured over SDO, started) and enabled again: silent meanwhile, never a fault
    # that stays; the service active again (a starved guest: within 30 s)
    assert [(e, n) for e, n, _ in reboots] == [("cia402_reboot_started", 2), ("cia402_reboot_done", 2)], reboots
    assert active_again, notes[-8:]
    # a starved guest may starve the simulator past the feedback timeout: silent, then heard again; nothing else
    assert all(kind == "silent" for _, kind, _ in before_kill), before_kill
    assert active_before_kill, notes[-5:]
    assert held and held_after_s <= 2.0, notes[-5:]
    # found by the TPDOs missing for 20 SYNCs or by the feedback timeout (100 ms), whichever comes first: in a
    # starved guest the loop's ticks come late, so fewer than 20 SYNCs go out in 100 ms
    assert after_kill and after_kill[0][1] == "silent" and after_kill[0][0] - killed_s <= 2.0, (after_kill[:3], t0)
