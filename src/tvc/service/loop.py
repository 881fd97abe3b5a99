"""The driver service: the fixed-rate loop around ``Driver.step``, with systemd notify and structured logs.

Each tick: sleep until the deadline and take the frames that came meanwhile (``ActuatorBus.receive_until``,
which returns the wake time), step the pure driver with them, the setpoint, the requests, the retuned
parameters and the measured period, send its frames, hand the status to the telemetry sinks (which must not
block), log events. Two clock reads per tick: the wake and the end of the work (which is also where the next
wait starts), and one of the thread's CPU clock after it (``tvc.service.cpu``); the counters of the adapters
are gathered at ``_COUNTERS_HZ`` (and on events), not every tick. The status handed on is a new frozen record
built once per tick from the driver's (its fields by position, with the loop's parts); nothing changes it
afterwards. A tick that starts more than one period after its deadline is late and counted; after five
periods of delay the schedule restarts from now instead of trying to catch up (the ``stopped`` event gives the
ticks, the late ones, the resyncs and the time they skipped, the longest gap between two ticks, the longest tick's
work and the failed sends: what a test needs to hold the bus's frames against the schedule). With ``control.load_monitor``, the
monitor runs in a process of its own (``control.load_monitor_process``, the default: ``tvc.service.loads_worker``),
fed each step's sample and feeding its results into the next step; otherwise the step does half of the monitor's
50 Hz work when at least ``_LOADS_SLACK_NS`` of the period is left at the wake (docs/model-in-the-loop.md, "In the
service").

The adapters are supervised (``tvc.service.supervise``, in its own thread): each tick takes the supervisor's
adapter faults into the step, and the WATCHDOG is withheld once a critical adapter is lost (``healthy``). The CAN
side runs in this thread: an exception escaping it is caught here and makes it dead (``ActuatorBus.escaped``).
"""

from __future__ import annotations

import queue
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from tvc.config import Config
from tvc.control.cia402_bus import EmcyNote, RebootNote
from tvc.control.driver import Driver, LoadsFailed, Retune, StepInput, StepOutput, TareNote, TareOutcome
from tvc.control.fouling import LoadMonitor, ResidualMapState
from tvc.control.status import Counts, Event, LoadsRecord, ServiceState, StateChanged, severity
from tvc.control.tick import NO_REQUESTS, ControlCore, Requests
from tvc.io.can_adapter import ActuatorBus
from tvc.io.counts import CanBusCounts, CpuView, IoCounts, LoopView, Rejected, ServiceStatus, service_status
from tvc.io.log import EventLog
from tvc.io.mailbox import SetpointMailbox
from tvc.io.notify import Notifier
from tvc.io.param_store import ParamStore
from tvc.io.records import to_json
from tvc.io.residual_file import ReferenceReport
from tvc.protocol.codec import Codec
from tvc.service.cpu import CpuMeter
from tvc.service.loads_worker import LoadsWorker
from tvc.service.supervise import SupervisorThread

Sink = Callable[[int, ServiceStatus, tuple[Event, ...]], None]  # (now_ns, status, events)
LoadsSink = Callable[[LoadsRecord, int], None]  # (record, stamp_ns)
_COUNTERS_HZ = 20.0
# the service's CPU figures (``CpuMeter.view``: the rings sorted, every thread's clock read; about 0.3 ms) are
# refreshed with every tenth gathering of the counters: 2 Hz, the shares over the last second
_CPU_EVERY = 10
# the load monitor's work, one half a tick (the estimate, about 1 ms; the test, about 0.6 ms), is done in a step
# only if this much of the period is left at the wake (the tick's own work, about 1 ms, and 2 ms for the half);
# otherwise it waits for the next tick
_LOADS_SLACK_NS = 3_000_000


class RequestBox:
    """E-stop, clear, tare and stop requests from any thread or interface, taken by the loop once per tick.

    The requests go through a ``queue.SimpleQueue``, whose ``put`` is reentrant: the signal handlers
    (SIGTERM, SIGUSR1, SIGUSR2) run in the loop's own thread and may interrupt ``take`` itself. With a lock
    a signal that arrived while the loop held it deadlocked the service.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._stop = False

    def tare(self) -> None:
        """Zero the load monitor's force readings (the propeller stopped, at rest): ``LoadMonitor.tare``."""
        self._q.put("tare")

    def estop(self) -> None:
        self._q.put("estop")

    def clear(self) -> None:
        self._q.put("clear")

    def stop(self) -> None:
        self._stop = True  # a plain assignment: safe from a signal handler

    @property
    def stopping(self) -> bool:
        return self._stop

    def take(self) -> Requests:
        if self._q.empty():  # nearly every tick: no request, no set, no exception
            return _STOP if self._stop else NO_REQUESTS
        asked: set[str] = set()
        while True:
            try:
                asked.add(self._q.get_nowait())
            except queue.Empty:
                break
        return Requests("estop" in asked, "clear" in asked, self._stop, "tare" in asked)


_STOP = Requests(stop=True)
STALLS_KEPT = 256
LOADS_PROCESS = "loads_process"  # the load monitor's process in the service's CPU figures


@dataclass
class LoopStats:
    period_ns: int
    ticks: int = 0
    late_ticks: int = 0
    resyncs: int = 0
    # the schedule's jumps at the resyncs after the first tick (the lateness each dropped): from the first tick to
    # the last the schedule advanced (ticks - 1) periods plus this, and each tick woke 0-5 periods after it
    resync_skipped_ns: int = 0
    max_gap_ns: int = 0  # the longest time between two ticks' wakes
    last_period_ns: int = 0
    tick_work_ns: int = 0
    max_tick_work_ns: int = 0
    recent_late: deque = field(default_factory=lambda: deque(maxlen=200))
    # (the tick's start, the time since the tick before) of every gap of more than five periods, the latest
    # STALLS_KEPT; with last_tick_ns, what a test needs to tell a starved loop from a held one
    stalls: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=STALLS_KEPT))
    last_tick_ns: int = 0
    loads_records: int = 0  # load estimates made and tested (50 Hz)
    loads_deferred: int = 0  # halves of that work put off to the next tick's slack
    loads_work_ns: int = 0  # the last step's work that did a half (the tick's work included)
    max_loads_work_ns: int = 0
    cpu: CpuView | None = None  # the service's own CPU (``CpuMeter.view``), refreshed with the counters

    def view(self) -> LoopView:
        return LoopView(
            rate_hz=1e9 / self.period_ns,
            ticks=self.ticks,
            late_ticks=self.late_ticks,
            resyncs=self.resyncs,
            last_period_ms=self.last_period_ns / 1e6,
            tick_work_us=self.tick_work_ns / 1e3,
            max_tick_work_us=self.max_tick_work_ns / 1e3,
            cpu=self.cpu,
        )


class Service:
    def __init__(
        self,
        cfg: Config,
        actuators: ActuatorBus,
        mailbox: SetpointMailbox,
        log: EventLog,
        notifier: Notifier | None = None,
        requests: RequestBox | None = None,
        codec: Codec | None = None,
        reference: ResidualMapState | None = None,
    ) -> None:
        """``reference``: the commissioned residual map (``tvc.io.residual_file``), for the load monitor."""
        self.cfg = cfg
        # with ``control.load_monitor_process`` the monitor runs in a process of its own (``LoadsWorker``)
        self.driver = Driver(cfg, codec, loads_elsewhere=cfg.control.load_monitor_process, reference=reference)
        self.loads_worker = LoadsWorker(cfg, reference) if self.driver.loads_elsewhere else None
        self.actuators = actuators
        self.mailbox = mailbox
        self.log = log
        self.notifier = notifier or Notifier({})
        self.requests = requests or RequestBox()
        self.sinks: list[Sink] = []
        self.load_sinks: list[LoadsSink] = []
        self.params: ParamStore | None = None  # tuned values arrive here (MAVLink parameter protocol)
        # adapters' rejected-input counters by ``Rejected`` field (``mavlink``), and the telemetry consumers'
        # counters by ``IoCounts`` field (``recorder``, ``zenoh``): each a function returning that field's value
        self.counter_sources: dict[str, Callable[[], Mapping[str, int]]] = {}
        self.io_sources: dict[str, Callable[[], Any]] = {}
        self.stats = LoopStats(round(1e9 / cfg.control.rate_hz))
        self.cpu = CpuMeter()  # ``simulator_threads``: the names of the threads to leave out of the driver's CPU
        self.last_output: StepOutput | None = None  # the driver's, as the step made it
        self.last_status: ServiceStatus | None = None  # its status with the loop's parts
        self.ready_sent = False
        self._last_watchdog_ns = 0
        self.supervision: SupervisorThread | None = None  # the adapters' supervisor (tvc.service.app builds it)
        self.reference_report: ReferenceReport | None = None  # the commissioned residual map at start (app.build)

    @property
    def core(self) -> ControlCore:
        return self.driver.core

    @property
    def loads(self) -> LoadMonitor | None:
        """Thrust and lateral load, fouling and friction (tvc.control.fouling), with ``control.load_monitor``, where it
        runs in the loop's thread (None with ``control.load_monitor_process``: it runs in ``loads_worker``'s process)."""
        return self.driver.loads

    def add_sink(self, sink: Sink) -> None:
        self.sinks.append(sink)

    def status(self) -> ServiceStatus | None:
        """The newest status record (for queries), None before the first tick; never blocks the loop."""
        return self.last_status

    def run(self, duration_s: float | None = None) -> int:
        """The loop, until it stops (0) or raises."""
        worker = self.loads_worker
        if worker is not None:
            worker.start()
            if worker.pid is not None:
                self.cpu.watch_process(LOADS_PROCESS, worker.pid)
        try:
            return self._run(duration_s)
        finally:
            self.actuators.idle()  # its progress is the loop's: not expected any more
            if worker is not None:
                worker.stop()

    def _run(self, duration_s: float | None) -> int:
        period = self.stats.period_ns
        worker = self.loads_worker
        start = time.monotonic_ns()
        end = None if duration_s is None else start + int(duration_s * 1e9)
        deadline = last = work_end = start
        self.notifier.notify(STATUS="waiting for actuators")
        self.log.event("started", rate_hz=self.cfg.control.rate_hz, nodes=list(self.cfg.can.node_ids))
        stop_logged = False
        rejected: Rejected | None = None
        io: IoCounts | None = None
        next_counters = start
        gathered = 0
        self.cpu.start(start)
        while True:
            deadline += period
            try:
                now, frames = self.actuators.receive_until(deadline, work_end)
            except Exception as exc:  # the CAN side's bug must not end the loop: it is dead, the supervisor says so
                self.actuators.escaped(exc)
                time.sleep(max(deadline - time.monotonic_ns(), 0) / 1e9)  # the tick's pace kept, whatever raised
                now, frames = time.monotonic_ns(), []
            late = now - deadline > period
            if late:
                self.stats.late_ticks += 1
            self.stats.recent_late.append(late)
            if now - deadline > 5 * period:
                if self.stats.ticks:
                    self.stats.resync_skipped_ns += now - deadline
                deadline = now
                self.stats.resyncs += 1
            if now - last > 5 * period:
                self.stats.stalls.append((now, now - last))
            if last != start:
                self.stats.max_gap_ns = max(self.stats.max_gap_ns, now - last)
            if end is not None and now >= end:
                self.requests.stop()
            if self.requests.stopping and not stop_logged:
                stop_logged = True
                self.notifier.notify(STOPPING="1", STATUS="stopping: neutral, then disable")
                self.log.event("stopping")
            inp = StepInput(
                now,
                now - last,
                tuple(frames),
                self.mailbox.latest(),
                self.requests.take(),
                self._retune(),
                self.actuators.bus_ok(now),
                deadline + period - now >= _LOADS_SLACK_NS,
                adapter_faults=() if self.supervision is None else self.supervision.faults,
                loads_feed=None if worker is None else worker.take(),
            )
            out = self.driver.step(inp)
            try:
                self.actuators.send(out.frames, now)
            except Exception as exc:  # as the receive's
                self.actuators.escaped(exc)
            if worker is not None:
                worker.submit(now, out.status, out.loads_tare)
            last = self.stats.last_tick_ns = now
            self.stats.ticks += 1
            self.stats.last_period_ns = inp.period_ns
            if now >= next_counters or out.events:
                next_counters = now + int(1e9 / _COUNTERS_HZ)
                rejected, io = self._counters()
                if worker is not None:  # the halves the monitor's process did, for the CPU meter (at 20 Hz, not every tick)
                    for half, cpu_ns in worker.take_halves():
                        self.cpu.half(half, cpu_ns)
                if gathered % _CPU_EVERY == 0:
                    self.stats.cpu = self.cpu.view(now)
                gathered += 1
            status = service_status(out.status, self.stats.view(), rejected, io)
            self.last_output, self.last_status = out, status
            self._after_tick(now, out, status)
            work_end = time.monotonic_ns()
            self.stats.tick_work_ns = work = work_end - now
            self.stats.max_tick_work_ns = max(self.stats.max_tick_work_ns, work)
            if out.loads_worked:
                self.stats.loads_work_ns = work
                self.stats.max_loads_work_ns = max(self.stats.max_loads_work_ns, work)
                self.cpu.tick("estimate" if self.driver.loads is not None and self.driver.loads.pending else "test")
            else:
                self.cpu.tick()
            if self.core.state == ServiceState.STOPPED:
                st = self.stats
                self.log.event(
                    "stopped",
                    ticks=st.ticks,
                    late_ticks=st.late_ticks,
                    resyncs=st.resyncs,
                    resync_skipped_ms=round(st.resync_skipped_ns / 1e6, 3),
                    max_gap_ms=round(st.max_gap_ns / 1e6, 3),
                    max_tick_work_ms=round(st.max_tick_work_ns / 1e6, 3),
                    can_send_errors=self.actuators.send_errors,
                )
                return 0

    def _retune(self) -> Retune | None:
        """What the parameter protocol tuned since the last tick, if anything."""
        if self.params is None:
            return None
        control, tilt_max_deg = self.params.take_control(), self.params.take_tilt_max()
        return None if control is None and tilt_max_deg is None else Retune(control, tilt_max_deg)

    def _loads(self, now: int, out: StepOutput) -> None:
        """The load monitor's part of the step: the counts, its notes in the log, its record to the sinks."""
        self.stats.loads_deferred += out.loads_deferred
        for note in out.notes:
            if isinstance(note, LoadsFailed):
                self.log.limited("loads_failed", "loads_failed", level="error", error=note.error)
            elif isinstance(note, TareNote):
                self._log_tare(note)
            elif isinstance(note, EmcyNote):
                e = note.emcy
                self.log.event(
                    "cia402_emcy",
                    level="info" if e.code == 0 else "warning",
                    node=e.node,
                    leg=note.leg,
                    code=f"0x{e.code:04X}",
                    name=e.name,
                    register=f"0x{e.register:02X}",
                    detail=e.text,
                )
            elif isinstance(note, RebootNote):
                self.log.event(
                    f"cia402_reboot_{note.outcome}",
                    level="error" if note.outcome == "failed" else "warning" if note.outcome == "started" else "info",
                    node=note.node,
                    leg=note.leg,
                    elapsed_s=round(note.elapsed_s, 3),
                    detail=note.detail,
                )
        record = out.loads
        if record is None:
            return
        self.stats.loads_records += 1
        for sink in self.load_sinks:
            try:
                sink(record, now)
            except Exception as exc:  # as the status sinks
                self.log.event("sink_failed", level="error", error=repr(exc))

    def _log_tare(self, note: TareNote) -> None:
        if note.outcome == TareOutcome.STARTED:
            self.log.event("tare_started")
        elif note.outcome == TareOutcome.REFUSED:
            self.log.event("tare_refused", level="warning", reason=note.reason)
        elif (tare := note.result) is not None:
            self.log.event(
                note.outcome.value,
                level="info" if tare.done else "warning",
                reason=tare.reason or None,
                force_zero_n=[round(f, 2) for f in tare.force_zero_n],
                thrust_before_n=None if tare.thrust_before_n is None else round(tare.thrust_before_n, 2),
            )

    def _counters(self) -> tuple[Rejected, IoCounts | None]:
        bus = self.driver.bus
        rejected = Rejected(
            can=Counts.of(bus.rejected),
            can_send_errors=self.actuators.send_errors,
            can_bus=CanBusCounts(error_frames=bus.error_frames, **self.actuators.counters()),
            setpoints=self.mailbox.counts(),
            **{name: Counts.of(fn()) for name, fn in self.counter_sources.items()},
        )
        io = IoCounts(**{name: fn() for name, fn in self.io_sources.items()}) if self.io_sources else None
        return rejected, io

    def _after_tick(self, now: int, out: StepOutput, status: ServiceStatus) -> None:
        for ev in out.events:
            self.log.event(ev.event.value, level=severity(ev).value, **to_json(ev))
            if isinstance(ev, StateChanged):
                faults = f" ({', '.join(k.value for k in ev.faults)})" if ev.faults else ""
                self.notifier.notify(STATUS=ev.state.value + faults)
        if not self.ready_sent and self.core.state != ServiceState.WAITING:
            self.ready_sent = True
            self.notifier.notify(READY="1", STATUS=self.core.state.value)
        interval = self.notifier.watchdog_interval_s
        if interval and now - self._last_watchdog_ns >= interval * 0.5e9 and self.healthy(now):
            self._last_watchdog_ns = now
            self.notifier.notify(WATCHDOG="1")
        for sink in self.sinks:
            try:
                sink(now, status, out.events)
            except Exception as exc:  # a telemetry bug must never stop the thruster's loop
                self.log.event("sink_failed", level="error", error=repr(exc))
        self._loads(now, out)

    def healthy(self, now_ns: int) -> bool:
        """What the WATCHDOG says: the bus takes sends, most ticks are on time, no critical adapter is lost and the
        supervisor itself runs."""
        recent = self.stats.recent_late
        late_ratio = sum(recent) / len(recent) if recent else 0.0
        sup = self.supervision
        supervised = sup is None or (not sup.critical_lost and sup.health().alive)
        return self.actuators.bus_ok(now_ns) and late_ratio < 0.5 and supervised
