"""A seeded CAN fuzz on vcan against `tvc run` and `tvc sim` as separate processes (issue 15.8).

The fuzzer in this process sends, through the kernel's CAN stack, frames in the protocol's identifier space
(``tests/support/can_fuzz.py``): random lengths and payloads on every node and command, heartbeats from
unknown nodes, replayed frames and stale counters, forged feedback with wild lengths and answers with
non-finite values, a flood of the frames of 2 s of a half-loaded 1 Mbit/s bus (two cangen processes, as fast
as they can send), then well-formed random commands for the simulator.
Its socket hears every frame but its own, so every GroupTarget the driver sends is read back off the bus.
Asserted: no target outside the stroke, the faults the table names (and only then), both processes alive
and answering at the end, and a clean exit.
"""

import json
import subprocess
import threading
import time

import can
import pytest

from tests.support.can_fuzz import CanFuzzer, frames_per_s
from tests.support.processes import start_tvc as start
from tvc.config import load_config
from tvc.protocol.codec import GROUP_NODE, Codec, CodecError, Command, GroupTarget, Heartbeat, frame_id, split_id

pytestmark = pytest.mark.vcan
SEED = 1508


def events(log, name):
    out = []
    for line in log.read_text().splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("event") == name:
            out.append(e)
    return out


class Fuzzer:
    """Sends the fuzz and hears everything else on the bus (a socket does not receive its own frames)."""

    def __init__(self, channel, codec, node_ids):
        # kernel-side filters: this socket hears only the driver's GroupTargets and the legs' heartbeats and
        # feedback (the flood from cangen is not read back here)
        heard = [frame_id(GROUP_NODE, Command.TARGET)] + [
            frame_id(n, c) for n in node_ids for c in (Command.HEARTBEAT, Command.FEEDBACK)
        ]
        self.bus = can.Bus(interface="socketcan", channel=channel, can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in heard])
        self.codec = codec
        self.targets, self.heartbeats, self.feedback = [], [], []
        self.sent = self.enobufs = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._listen, daemon=True)
        self.thread.start()

    def _listen(self):
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            if split_id(msg.arbitration_id)[1] == Command.FEEDBACK:
                self.feedback.append((msg.arbitration_id, bytes(msg.data), False))
                del self.feedback[:-50]
            try:
                m = self.codec.decode(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
            except CodecError:
                continue
            if isinstance(m, GroupTarget):
                self.targets.append((time.monotonic(), m.lengths_mm))
            elif isinstance(m, Heartbeat):
                self.heartbeats.append((time.monotonic(), m))

    def send(self, frames):
        for aid, data, ext in frames:
            for _ in range(100):  # ENOBUFS: the interface's queue is full; the kernel drains it in microseconds
                try:
                    self.bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=ext))
                    self.sent += 1
                    break
                except can.CanOperationError:
                    self.enobufs += 1
                    time.sleep(0.0005)

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.bus.shutdown()


def wait_state(log, state, after, timeout_s, now=True):
    """Is (``now``), or was, ``state`` the service's state since its ``after``-th state event, within the timeout?"""
    end = time.monotonic() + timeout_s
    while True:
        states = [e["state"] for e in events(log, "state")[after:]]
        if (states[-1:] == [state]) if now else (state in states):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.1)


def test_a_seeded_can_fuzz_never_commands_outside_the_stroke_and_both_processes_survive(vcan, tmp_path, capsys):
    cfg = load_config()
    codec = Codec.from_file()
    conf = tmp_path / "vehicle.toml"
    conf.write_text("[telemetry]\nzenoh_enabled = false\nrecord = false\n")
    sim_log, run_log = tmp_path / "sim.log", tmp_path / "run.log"
    sim = start(["sim", "--interface", "socketcan", "--channel", vcan], sim_log)
    run = start(["run", "--config", str(conf), "--no-mavlink", "--interface", "socketcan", "--channel", vcan], run_log)
    fuzzer = Fuzzer(vcan, codec, cfg.can.node_ids)
    fuzz = CanFuzzer(SEED, codec, cfg.can.node_ids)
    report = {}
    try:
        assert wait_state(run_log, "active", 0, 60), run_log.read_text()[-2000:]
        end = time.monotonic() + 10.0  # real feedback to replay
        while len(fuzzer.feedback) < 6 and time.monotonic() < end:
            time.sleep(0.02)
        assert len(fuzzer.feedback) >= 6
        n_states = len(events(run_log, "state"))

        # 1. junk, unknown nodes' heartbeats, replayed frames and stale counters: rejected, nothing moves
        t0 = time.monotonic()
        for _ in range(20):
            fuzzer.send([fuzz.junk() for _ in range(100)] + [fuzz.foreign_heartbeat() for _ in range(10)])
            real = fuzzer.feedback[-6:]
            fuzzer.send(real + [fuzz.stale(f) for f in real])
            time.sleep(0.05)
        time.sleep(0.5)  # more than the feedback timeout: a fault the junk caused would show by now
        report["junk_s"] = round(time.monotonic() - t0, 2)
        faults = [(e["kind"], e.get("leg"), e["detail"]) for e in events(run_log, "fault")]
        # none of it is a fault; only "silent" can show: the guest's one CPU runs the fuzzer, the simulator and the
        # driver, and a starved simulator misses the 100 ms feedback timeout now and then (held, then recovered)
        assert all(kind == "silent" for kind, _, _ in faults), faults
        report["junk_silent_faults"] = len(faults)
        assert wait_state(run_log, "active", 0, 30)
        n_states = len(events(run_log, "state"))
        rejected = [m.rejected_frames for t, m in fuzzer.heartbeats if t > t0]
        assert rejected and max(rejected) > 0  # the simulator counted what was addressed to it and did not fit

        # 2. forged feedback for leg 2 at 1 kHz (0 mm, then the 20-bit maximum, 0.15 s each), non-finite answers,
        #    until the driver has taken one for a reading and disabled (a starved guest gives this process few
        #    chances to send, and the simulator's real frames may come after the forged ones in a tick)
        t0 = checked = time.monotonic()
        while time.monotonic() - t0 < 30.0:
            length = 0.0 if (time.monotonic() - t0) % 0.3 < 0.15 else 1048.575
            fuzzer.send([fuzz.forged_feedback(2, length), fuzz.forged_param_answer(2)])
            time.sleep(0.001)
            if time.monotonic() - checked > 0.1:  # the log, read at 10 Hz
                checked = time.monotonic()
                if wait_state(run_log, "disabled", n_states, 0.0, now=False):
                    break
        assert wait_state(run_log, "disabled", n_states, 15, now=False), events(run_log, "state")[n_states:]
        kinds = {(e["kind"], e.get("leg")) for e in events(run_log, "fault")}
        assert ("out_of_stroke", 1) in kinds, kinds  # the table's action for it: disable
        assert wait_state(run_log, "active", n_states, 30), [e["state"] for e in events(run_log, "state")[n_states:]]
        report["forged_recovered_s"] = round(time.monotonic() - t0, 2)

        # 3. a flood by two cangen processes, as fast as they can send (-g 0, polling on ENOBUFS): heartbeats of an
        #    unknown node (9), and random lengths and payloads on an id of leg 1 that the protocol does not define
        #    (command 8); together about 2 s of a 1 Mbit/s bus at 50 % load. How fast the kernel takes them is the
        #    host's (reported: well above 50 % of the bus where the guest has its CPU to itself)
        flood = [
            ["cangen", vcan, "-I", f"{frame_id(9, Command.HEARTBEAT):03X}", "-L", "8", "-D", "r"],
            ["cangen", vcan, "-I", f"{frame_id(1, 8):03X}", "-L", "r", "-D", "r"],
        ]
        per_process = round(frames_per_s(0.5))  # 2 s of half the bus, between the two
        t0 = time.monotonic()
        procs = [subprocess.Popen([*c, "-g", "0", "-p", "100", "-n", str(per_process)]) for c in flood]
        assert all(p.wait(120) == 0 for p in procs)  # every frame sent
        elapsed = time.monotonic() - t0
        report["flood_frames"] = 2 * per_process
        report["flood_load_percent"] = round(100 * 2 * per_process / elapsed / frames_per_s(1.0), 1)
        flood_states = len(events(run_log, "state"))
        # the guest's one CPU is shared by the three processes and the flood: a starved loop may hold for a moment,
        # then recovers
        assert wait_state(run_log, "active", 0, 30), events(run_log, "state")[flood_states - 3 :]

        # 4. well-formed random commands for the simulator (targets, controls, parameter writes with NaN/inf)
        fuzzer.send([fuzz.to_actuators() for _ in range(1000)])
        t_end = time.monotonic()

        def answering():
            return {m.node for t, m in fuzzer.heartbeats if t > t_end} == set(cfg.can.node_ids)

        end = time.monotonic() + 10.0
        while not answering() and time.monotonic() < end:
            time.sleep(0.05)
        assert sim.poll() is None and run.poll() is None  # both alive
        assert answering()  # the simulator answers
        lim = cfg.limits
        lengths = [x for _, legs in fuzzer.targets for x in legs]
        report["group_targets"] = len(fuzzer.targets)
        report["target_range_mm"] = [round(min(lengths), 3), round(max(lengths), 3)]
        assert len(fuzzer.targets) > 100 and lim.stroke_min_mm <= min(lengths) and max(lengths) <= lim.stroke_max_mm
        report["frames_sent"] = fuzzer.sent  # by this process; the flood's come on top
        report["enobufs"] = fuzzer.enobufs
        report["faults"] = sorted({e["kind"] for e in events(run_log, "fault")})
    finally:  # the processes end here even when an assertion failed: left running, they would warn in the next test
        fuzzer.close()
        for p in (run, sim):
            if p.poll() is None:
                p.terminate()
        codes = []
        for p in (run, sim):
            try:
                codes.append(p.wait(20))
            except subprocess.TimeoutExpired:
                p.kill()
                codes.append(p.wait())
    assert codes == [0, 0], codes
    for log in (run_log, sim_log):
        assert "Traceback" not in log.read_text(), log.read_text()[-3000:]
    with capsys.disabled():
        print(f"\n[report] CAN fuzz on vcan: {report}")
