"""Adapter: a Simulator on a python-can bus, paced to the monotonic clock."""

from __future__ import annotations

import time

import can

from firmware_sim.sim import Frame, Simulator
from tvc.io.can_io import FrameIO
from tvc.io.log import EventLog
from tvc.io.worker import Worker
from tvc.protocol.codec import FirmwareState

_IDLE_WAKE_S = 0.005
# A starved process catches its physics up in one go. Real firmware would have sent each feedback at its
# time; sent now, the backlog would reach the driver as a burst of readings spread over the stall but
# stamped together, which looks like a jumping sensor. Feedback computed more than this long ago is dropped.
_BACKLOG_NS = 10_000_000
# Catching up, the runner hands the interpreter over between chunks of ``_HANDOVER_STEPS`` physics steps: in the
# driver's process (``tvc run --with-sim``) it would otherwise hold it for several steps and a model refresh at once
# while the driver's loop waits past its deadline (at 1 kHz, most late ticks). Real firmware runs on its own
# processors and never stalls the driver. ``time.sleep(0)`` would not hand it over: the releasing thread takes the
# interpreter back before a waiting one wakes. A starved host makes each hand-over last far longer than asked; the
# physics would then fall further behind with every chunk and the actuators go silent. So the runner hands over
# only while its catch-up runs at least ``_HANDOVER_GAIN`` times as fast as real time (its lag shrinks by a fixed
# fraction each catch-up, however starved the host), and runs the rest in one go, as without hand-over.
_HANDOVER_STEPS = 2
_HANDOVER_S = 100e-6
_HANDOVER_GAIN = 4 / 3
_WATCHDOG_TRIP = {FirmwareState.ENABLED, FirmwareState.HOLDING}  # the command watchdog's trip and its resumption


class SimRunner(Worker):
    thread_name = "firmware_sim"

    """Feeds received frames to the simulator, advances it in real time and sends what it answers."""

    def __init__(self, sim: Simulator, bus: can.BusABC, log: EventLog | None = None) -> None:
        super().__init__()
        self.sim = sim
        self.bus = bus
        self.io = FrameIO(bus)
        self.log = log or EventLog("firmware_sim")
        self.send_errors = 0
        self.recv_errors = 0
        self.backlog_dropped = 0
        self.frames_in = 0
        self.frames_out = 0
        self._states = [fw.state for fw in sim.nodes]

    def run(self, duration_s: float | None = None) -> None:
        sim = self.sim
        t0 = time.monotonic_ns()
        sim_t0 = sim.now_ns
        end = None if duration_s is None else t0 + int(duration_s * 1e9)
        now = t0
        while not self._stop.is_set():
            if end is not None and now >= end:
                break
            target_ns = sim_t0 + (now - t0)
            for frame in self._catch_up(target_ns, now):
                if frame.timestamp_ns < target_ns - _BACKLOG_NS and sim.is_feedback(frame.arbitration_id):
                    self.backlog_dropped += 1  # computed while catching up after a stall: stale, not sent
                    continue
                self._send(frame)
            self._report_states()
            while sim.applied:  # an onset (``--extra-load ITEM@T``) on the simulator's clock, as the monotonic instant
                at_ns, item = sim.applied.pop(0)
                self.log.event("extra_load_applied", item=item, sim_ns=at_ns, onset_mono_ns=t0 + (at_ns - sim_t0))
            # Sleep until a frame arrives or at most _IDLE_WAKE_S: physics catches up in chunks, answers to a
            # command go out at once, periodic frames at most _IDLE_WAKE_S late (a firmware's 5 ms task).
            # frames waiting for their physics step: wake within a step, so a SYNC is answered in the step it came
            woke = self.io.wait(sim.step_ns / 1e9 if sim.inbox else _IDLE_WAKE_S)
            now = time.monotonic_ns()  # one clock read per wake: on user-mode Linux it is a system call
            try:
                while woke and (msg := self.io.recv_nowait()) is not None:
                    self.frames_in += 1
                    arrived_ns = sim_t0 + (now - t0)  # on the simulator's clock
                    sim.receive(Frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_error_frame, arrived_ns))
            except (can.CanError, OSError) as exc:  # the interface went down (ENETDOWN): the firmware runs on
                self.recv_errors += 1
                self.log.limited("receive_failed", "receive_failed", error=str(exc))

    def _catch_up(self, target_ns: int, began_ns: int) -> list[Frame]:
        """``sim.advance(target_ns)`` in chunks with a hand-over between them while the catch-up gains on real time
        (``began_ns``: the wake's monotonic clock; a catch-up of one chunk reads no clock)."""
        sim = self.sim
        chunk_ns = _HANDOVER_STEPS * sim.step_ns
        sim_began_ns = sim.now_ns
        frames = sim.advance(min(target_ns, sim.now_ns + chunk_ns))
        while sim.now_ns + sim.step_ns <= target_ns:
            if (time.monotonic_ns() - began_ns) * _HANDOVER_GAIN > sim.now_ns - sim_began_ns:
                return frames + sim.advance(target_ns)
            time.sleep(_HANDOVER_S)
            frames += sim.advance(min(target_ns, sim.now_ns + chunk_ns))
        return frames

    def _send(self, frame: Frame) -> None:
        try:
            self.io.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False))
            self.frames_out += 1
        except can.CanError as exc:
            self.send_errors += 1
            self.log.limited("send_failed", "send_failed", error=str(exc))

    def _report_states(self) -> None:
        for i, fw in enumerate(self.sim.nodes):
            if fw.state != self._states[i]:
                node, state, previous, errors = fw.node, fw.state.name, self._states[i].name, int(fw.errors)
                if {fw.state, self._states[i]} == _WATCHDOG_TRIP:  # a starved driver trips it often: limited
                    self.log.limited(
                        f"watchdog_{node}",
                        "actuator_state",
                        "info",
                        node=node,
                        state=state,
                        previous=previous,
                        error_flags=errors,
                    )
                else:
                    self.log.event("actuator_state", node=node, state=state, previous=previous, error_flags=errors)
                self._states[i] = fw.state

    def _run(self) -> None:
        self.run()
