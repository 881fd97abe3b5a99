"""The supervisor of the service's adapters: its decisions (pure, in virtual time) and the thread that acts on them.

``Supervisor.assess(now_ns, healths)`` takes each adapter's ``WorkerHealth`` snapshot and says which are dead (the
thread is not alive: an exception escaped ``_run``, or the child process exited) or wedged (alive, but no
progress, ``_beat``, for ``adapters.wedge_timeout_s``), as a ``Fault`` of kind ``adapter_dead`` or
``adapter_wedged`` naming the adapter, and which are due for a restart. A critical adapter's fault
(``tvc.faults.CRITICAL_ADAPTERS``: the MAVLink device, the CAN side) latches until the service restarts: the
driver takes it to the configured action (neutral by default) and the loop withholds systemd's WATCHDOG
(``Service.healthy``), so that ``Restart=on-watchdog`` restarts the service. Another adapter's fault is reported
(the driver's ``report`` action) and, with ``adapters.restart``, the adapter is restarted after
``restart_backoff_s``, doubled for each further failure up to ``restart_backoff_max_s``; a restarted adapter that
stays sound that long starts again at the first delay. Its fault clears once the new instance's health is sound.

``SupervisorThread`` polls the snapshots every ``POLL_S`` off the control loop's thread, logs each verdict, and
restarts adapters through their ``Slot`` (which builds a fresh instance: a wedged thread cannot be trusted to
stop, so the old one is abandoned with its stop event set), each restart in a thread of its own: starting the
live view's process may take seconds, and the polls, the critical adapters' above all, must not wait for it.
Docs: docs/faults.md, "When an adapter fails".
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any, Generic, Protocol, TypeVar

from tvc.config import AdaptersConfig
from tvc.control.status import Fault
from tvc.faults import CRITICAL_ADAPTERS, FaultKind
from tvc.io.counts import AdapterView, SupervisorCounts
from tvc.io.log import EventLog
from tvc.io.worker import Worker, WorkerHealth

POLL_S = 0.1  # how often the thread takes the snapshots: detection is at most this late
# a poll this much later than the one before: the whole process was stalled (a starved host), the adapters with it;
# their bound starts again at this poll instead of finding them all wedged
STALL_S = 0.5


@dataclass(frozen=True, slots=True)
class Verdict:
    """A change the supervisor found: an adapter failed (``fault``), or became sound again (``fault`` None)."""

    adapter: str
    fault: Fault | None
    restart_in_s: float | None = None  # when a restart is due after this failure (None: never)


@dataclass(frozen=True, slots=True)
class Assessment:
    faults: tuple[Fault, ...]  # every adapter fault active now, for ``StepInput.adapter_faults``
    verdicts: tuple[Verdict, ...]  # the changes since the last assessment
    restart: tuple[str, ...]  # the adapters to restart now
    critical_lost: bool  # a critical adapter has failed (latched)


@dataclass
class _Adapter:
    name: str
    critical: bool
    fault: Fault | None = None
    failures: int = 0  # in a row, without a sound stretch of ``restart_backoff_max_s`` between
    restart_at_ns: int | None = None
    restarts: int = 0
    sound_since_ns: int | None = None
    awaiting: bool = False  # restarted: the new instance's first verdict is due
    error: str | None = None
    errors: int = 0


class Supervisor:
    """The decisions, pure: feed it snapshots and the time; it keeps each adapter's record."""

    def __init__(self, cfg: AdaptersConfig, critical: frozenset[str] = CRITICAL_ADAPTERS, stall_s: float | None = None) -> None:
        """``stall_s``: a poll more than this after the one before follows a stall of the whole process (None: the
        caller polls when it likes, as a test in virtual time)."""
        self.cfg = cfg
        self.critical = critical
        self._wedge_ns = round(cfg.wedge_timeout_s * 1e9)
        self._stall_ns = None if stall_s is None else round(stall_s * 1e9)
        self._last_poll_ns: int | None = None
        self._resumed_ns: int | None = None  # the first poll after the last stall
        self._adapters: dict[str, _Adapter] = {}
        self.critical_lost = False
        self.stalls = 0

    def backoff_s(self, failures: int) -> float:
        """The delay before the restart after the ``failures``-th failure in a row (1, 2, 4, ... up to the cap)."""
        return min(self.cfg.restart_backoff_s * 2 ** max(failures - 1, 0), self.cfg.restart_backoff_max_s)

    def _record(self, name: str) -> _Adapter:
        a = self._adapters.get(name)
        if a is None:
            a = self._adapters[name] = _Adapter(name, name in self.critical)
        return a

    def _judge(self, h: WorkerHealth, now_ns: int) -> Fault | None:
        if not h.alive:
            return Fault(FaultKind.ADAPTER_DEAD, None, f"{h.name}: {h.error or 'ended'}", h.name)
        if h.progress_ns is None:
            return None
        since_ns = h.progress_ns if self._resumed_ns is None else max(h.progress_ns, self._resumed_ns)
        if now_ns - since_ns > self._wedge_ns:
            idle_s = (now_ns - h.progress_ns) / 1e9
            return Fault(FaultKind.ADAPTER_WEDGED, None, f"{h.name}: no progress for {idle_s:.1f} s", h.name)
        return None

    def assess(self, now_ns: int, healths: Sequence[WorkerHealth]) -> Assessment:
        last, self._last_poll_ns = self._last_poll_ns, now_ns
        if self._stall_ns is not None and last is not None and now_ns - last > self._stall_ns:
            self._resumed_ns = now_ns  # everyone stalled with us: the wedge bound counts from now
            self.stalls += 1
        verdicts: list[Verdict] = []
        restart: list[str] = []
        for h in healths:
            a = self._record(h.name)
            a.error, a.errors = h.error, h.errors
            if a.critical and a.fault is not None:
                continue  # latched until the service restarts
            if a.restart_at_ns is not None:  # failed, waiting for its restart: the fault stays as it was found
                if now_ns >= a.restart_at_ns:
                    a.restart_at_ns = None
                    restart.append(a.name)
                continue
            fault = self._judge(h, now_ns)
            if fault is None:
                if a.fault is not None:
                    a.fault, a.awaiting = None, False
                    a.sound_since_ns = now_ns
                    verdicts.append(Verdict(a.name, None))
                elif a.sound_since_ns is not None and now_ns - a.sound_since_ns >= self.cfg.restart_backoff_max_s * 1e9:
                    a.failures, a.sound_since_ns = 0, None  # sound long enough: forgiven
                continue
            if a.fault is not None and not a.awaiting:
                continue  # found before (and not restarted, with ``adapters.restart`` off): nothing new
            a.fault, a.sound_since_ns, a.awaiting = fault, None, False
            if a.critical:
                self.critical_lost = True
                verdicts.append(Verdict(a.name, fault))
                continue
            a.failures += 1
            delay_s = self.backoff_s(a.failures) if self.cfg.restart else None
            if delay_s is not None:
                a.restart_at_ns = now_ns + round(delay_s * 1e9)
            verdicts.append(Verdict(a.name, fault, delay_s))
        faults = tuple(a.fault for a in self._adapters.values() if a.fault is not None)
        return Assessment(faults, tuple(verdicts), tuple(restart), self.critical_lost)

    def restarted(self, name: str, now_ns: int) -> int:
        """The adapter runs again as a new instance: judged from its next snapshot on. Returns its restarts."""
        a = self._record(name)
        a.restarts += 1
        a.awaiting = True  # its fault stays until the new instance is seen sound
        return a.restarts

    def restart_failed(self, name: str, now_ns: int, error: str) -> float | None:
        """Building or starting the new instance raised: the next try after the next, longer delay."""
        a = self._record(name)
        a.failures += 1
        a.error, a.errors = error, a.errors + 1
        if not self.cfg.restart:
            return None
        delay_s = self.backoff_s(a.failures)
        a.restart_at_ns = now_ns + round(delay_s * 1e9)
        return delay_s

    def counts(self) -> SupervisorCounts:
        return SupervisorCounts(
            tuple(
                AdapterView(
                    a.name,
                    a.critical,
                    "ok" if a.fault is None else a.fault.kind.value.removeprefix("adapter_"),
                    a.restarts,
                    a.failures,
                    a.errors,
                    a.error,
                )
                for a in self._adapters.values()
            ),
            self.critical_lost,
        )


def thread_stacks(depth: int = 6) -> dict[str, list[str]]:
    """Where each thread of the process is now, innermost frame last (``file:line function``), by thread name:
    logged with a wedged adapter, so that the log says what it waits on. From the frames alone (no source lines
    read: the supervisor's poll must stay quick on a starved host)."""
    names = {t.ident: t.name for t in threading.enumerate()}
    stacks: dict[str, list[str]] = {}
    for ident, frame in sys._current_frames().items():
        frames: list[str] = []
        f: FrameType | None = frame
        while f is not None and len(frames) < depth:
            frames.append(f"{f.f_code.co_filename.rsplit('/', 1)[-1]}:{f.f_lineno} {f.f_code.co_name}")
            f = f.f_back
        stacks[names.get(ident, str(ident))] = frames[::-1]
    return stacks


class Supervised(Protocol):
    def health(self) -> WorkerHealth: ...


W = TypeVar("W", bound=Supervised)


def _retire(w: Supervised) -> None:
    if isinstance(w, Worker):
        w.stop(0.5)


@dataclass
class Slot(Generic[W]):
    """One supervised adapter: its current instance, and how to build and start a fresh one (None: it cannot be
    restarted, as the critical ones)."""

    name: str
    current: W
    factory: Callable[[], W] | None = None
    stop: Callable[[W], None] = field(default=_retire)

    def health(self) -> WorkerHealth:
        h = self.current.health()
        return h if h.name == self.name else WorkerHealth(self.name, h.alive, h.error, h.progress_ns, h.errors)

    def restart(self) -> None:
        """Stop the old instance in a thread of its own (a wedged one may never return) and start a new one."""
        assert self.factory is not None
        old = self.current
        threading.Thread(target=self.stop, args=(old,), name=f"retire-{self.name}", daemon=True).start()
        self.current = self.factory()


class SupervisorThread(Worker):
    """Takes the snapshots every ``POLL_S``, keeps the faults for the loop (``faults``), logs, restarts."""

    thread_name = "supervisor"

    def __init__(
        self,
        cfg: AdaptersConfig,
        log: EventLog,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_verdict: Callable[[Verdict], None] | None = None,
    ) -> None:
        super().__init__()
        self.supervisor = Supervisor(cfg, stall_s=STALL_S)
        self.slots: list[Slot[Any]] = []
        self.log = log
        self.clock_ns = clock_ns
        self.on_verdict = on_verdict
        self.faults: tuple[Fault, ...] = ()  # swapped whole: the loop reads it every tick without a lock
        self.critical_lost = False
        self._lock = threading.Lock()
        self._closing = False

    def _after_stop(self) -> None:
        self._closing = True  # a restart still under way stops what it started (the service is closing)

    def add(self, slot: Slot[W]) -> Slot[W]:
        with self._lock:
            self.slots.append(slot)
        return slot

    def slot(self, name: str) -> Slot[Any] | None:
        return next((s for s in self.slots if s.name == name), None)

    def counts(self) -> SupervisorCounts:
        with self._lock:
            return self.supervisor.counts()

    def poll(self) -> Assessment:
        """One assessment, acted on (the thread's cycle; a test may call it directly)."""
        with self._lock:
            slots = list(self.slots)
            now = self.clock_ns()
            result = self.supervisor.assess(now, [s.health() for s in slots])
        self.faults, self.critical_lost = result.faults, result.critical_lost
        for v in result.verdicts:
            self._report(v)
        for name in result.restart:
            slot = next(s for s in slots if s.name == name)
            threading.Thread(target=self._restart, args=(slot,), name=f"restart-{name}", daemon=True).start()
        return result

    def _restart(self, slot: Slot[Any]) -> None:
        name = slot.name
        try:
            slot.restart()
        except Exception as exc:  # the adapter could not be built or started: try again later
            with self._lock:
                delay_s = self.supervisor.restart_failed(name, self.clock_ns(), f"{type(exc).__name__}: {exc}")
            self.log.event("adapter_restart_failed", level="error", adapter=name, error=repr(exc), retry_in_s=delay_s)
            return
        if self._closing:
            slot.stop(slot.current)
            return
        with self._lock:
            restarts = self.supervisor.restarted(name, self.clock_ns())
        self.log.event("adapter_restarted", level="warning", adapter=name, restarts=restarts)

    def _report(self, v: Verdict) -> None:
        if v.fault is None:
            self.log.event("adapter_sound", adapter=v.adapter)
        else:
            critical = v.adapter in self.supervisor.critical
            self.log.event(
                v.fault.kind.value,
                level="error" if critical else "warning",
                adapter=v.adapter,
                detail=v.fault.detail,
                critical=critical,
                restart_in_s=v.restart_in_s,
                **({"stacks": thread_stacks()} if v.fault.kind is FaultKind.ADAPTER_WEDGED else {}),
            )
        if self.on_verdict is not None:
            try:
                self.on_verdict(v)
            except Exception as exc:  # a notify failure must not stop the supervision
                self._note_error(exc)

    def _run(self) -> None:
        while not self._stop.wait(POLL_S):
            self._beat()
            try:
                self.poll()
            except Exception as exc:  # a bug here must not end the supervision; counted in its health
                self._note_error(exc)
                self.log.limited("supervisor_failed", "supervisor_failed", level="error", error=repr(exc))
