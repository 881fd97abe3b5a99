"""What the service adds to the driver's status: the loop's figures, its CPU, the adapters' counters and health.

The driver's step knows nothing of the adapters: its ``TickStatus`` (``tvc.control.status``) is the control's
part. The service loop completes it into a ``ServiceStatus`` with the loop's view (rates, late ticks, CPU), the
inputs rejected at each interface and the adapters' counters (recorder, Zenoh, the live view, the supervisor);
the telemetry hub adds its own queues' drops. Published and recorded as one record (``tvc.State``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from operator import attrgetter
from typing import Annotated

from tvc.control.status import Counts, TickStatus
from tvc.frozen import quick_init


@dataclass(frozen=True, slots=True)
class CpuStats:
    """A ring of the loop thread's CPU per tick: its median, p99 and max over the last ``n`` ticks."""

    median_us: float
    p99_us: float
    max_us: float
    n: Annotated[int, "ticks in the ring"]


@dataclass(frozen=True, slots=True)
class ThreadCpu:
    name: Annotated[str, "the thread's name (loop; the adapters' mavlink, zenoh, mcap, foxglove, script; firmware_sim; other)"]
    share: Annotated[float, "its CPU over the last window, as a fraction of one core"]
    cpu_s: Annotated[float, "its CPU since the loop started"]


@dataclass(frozen=True, slots=True)
class CpuView:
    """The service's own CPU from thread CPU clocks (tvc.service.cpu), refreshed at 2 Hz."""

    tick_us: Annotated[CpuStats, "the loop thread's CPU per tick (its wait included), the last 1000 ticks"]
    mean_tick_us: Annotated[float, "the loop thread's CPU per tick since it started"]
    loop_share: Annotated[float, "the loop thread's CPU over the window, as a fraction of one core"]
    driver_share: Annotated[
        float, "all the driver's threads and its load monitor's process (the simulator's left out) over the window, of one core"
    ]
    window_s: Annotated[float, "the window the shares are over (about 1 s)"]
    run_s: Annotated[float, "time since the loop started"]
    threads: Annotated[
        tuple[ThreadCpu, ...],
        "each thread's share, by name; other: the process's threads Python does not know (Zenoh's runtime); "
        "loads_process: the load monitor's process (control.load_monitor_process)",
    ]
    estimate_us: Annotated[
        CpuStats | None,
        "the ticks that did the load monitor's estimate half (the tick included); with the monitor in its own "
        "process, the half's CPU there",
    ] = None
    test_us: Annotated[
        CpuStats | None,
        "the ticks that did the load monitor's test half (the tick included); with the monitor in its own process, "
        "the half's CPU there",
    ] = None
    simulator_share: Annotated[float | None, "the in-process simulator's thread (tvc run --with-sim), of one core"] = None


@quick_init
@dataclass(frozen=True, slots=True)
class LoopView:
    rate_hz: Annotated[float, "the loop's nominal rate"]
    ticks: int
    late_ticks: Annotated[int, "ticks that started more than a period after their deadline"]
    resyncs: Annotated[int, "schedule restarts after five periods of delay"]
    last_period_ms: float
    tick_work_us: float
    max_tick_work_us: float
    cpu: Annotated[CpuView | None, "the service's own CPU (refreshed at 2 Hz)"] = None


@dataclass(frozen=True, slots=True)
class CanBusCounts:
    error_frames: int
    receive_errors: int
    reopens: int


@dataclass(frozen=True, slots=True)
class SetpointCounts:
    accepted: int
    superseded: Annotated[int, "accepted, then replaced before a tick took it"]
    rejected: Annotated[Counts, "by origin and reason"]


@dataclass(frozen=True, slots=True)
class Rejected:
    """Rejected inputs by interface (bad input is refused, counted and reported)."""

    can: Annotated[Counts, "CAN frames refused by reason"]
    can_send_errors: Annotated[int, "sends that failed (tx queue full, bus down)"]
    can_bus: CanBusCounts
    setpoints: SetpointCounts
    mavlink: Annotated[Counts | None, "MAVLink endpoint counters (when MAVLink is on)"] = None
    zenoh: Annotated[Counts | None, "Zenoh command queries refused, by reason (when Zenoh is on)"] = None


@dataclass(frozen=True, slots=True)
class RecorderCounts:
    written: int
    dropped: int
    files: int
    failed: Annotated[str | None, "why the recording stopped, if it did"] = None


@dataclass(frozen=True, slots=True)
class ZenohCounts:
    published: int
    errors: int
    dropped: int
    unsent: Annotated[int, "dropped while there was no session"]
    open: bool
    handler_errors: Annotated[int, "queries whose handler raised (never expected)"] = 0
    commands: Annotated[Counts, "commands that acted, by name"] = Counts()
    commands_refused: Annotated[Counts, "command queries refused, by reason (wildcard, no_payload, wrong_payload)"] = Counts()


@dataclass(frozen=True, slots=True)
class FoxgloveCounts:
    """The live view (``tvc run --foxglove``): this process's side and its server process's."""

    port: Annotated[int, "the WebSocket port it listens on (0 until the server process has started)"]
    sent: Annotated[int, "messages written to the server process"]
    dropped: Annotated[int, "dropped from the hub's queue (oldest first)"]
    pipe_dropped: Annotated[int, "dropped because the pipe to the server process was full"]
    pending_bytes: int
    logged: Annotated[int, "messages the server process logged to its clients"]
    errors: int
    clients: int
    subscriptions: int
    outbox_full: Annotated[int, "times a slow client's outbox was full (the SDK drops its oldest)"]
    outbox_dropped_reported: int
    running: bool


@dataclass(frozen=True, slots=True)
class AdapterView:
    """One supervised adapter, as the service's supervisor sees it (tvc.service.supervise)."""

    name: Annotated[str, "mavlink, can, zenoh, mcap, foxglove, script"]
    critical: Annotated[bool, "its loss takes the thruster to the configured action and withholds systemd's WATCHDOG"]
    state: Annotated[str, "ok, dead or wedged"]
    restarts: Annotated[int, "times it was restarted"]
    failures: Annotated[int, "failures in a row (the restart delay doubles with each)"]
    errors: Annotated[int, "errors its loop caught and survived, and the one that ended it"]
    error: Annotated[str | None, "the last of those"] = None


@dataclass(frozen=True, slots=True)
class SupervisorCounts:
    adapters: tuple[AdapterView, ...]
    critical_lost: Annotated[bool, "a critical adapter failed: the service waits for systemd to restart it"]


@dataclass(frozen=True, slots=True)
class IoCounts:
    recorder: RecorderCounts | None = None
    zenoh: ZenohCounts | None = None
    foxglove: FoxgloveCounts | None = None
    supervisor: Annotated[SupervisorCounts | None, "the adapters' health, as the service's supervisor sees it"] = None


@dataclass(frozen=True, slots=True)
class TelemetryCounts:
    dropped: Annotated[Counts, "items dropped per consumer queue"]


@quick_init
@dataclass(frozen=True, slots=True)
class ServiceStatus(TickStatus):
    """The driver's status with what the service adds (the loop, the rejected inputs, the adapters' counters)."""

    loop: Annotated[LoopView | None, "added by the service loop"] = None
    rejected: Annotated[Rejected | None, "added by the service loop (refreshed at 20 Hz and on events)"] = None
    io: Annotated[IoCounts | None, "telemetry consumers' counters, added by the service loop"] = None
    telemetry: Annotated[TelemetryCounts | None, "added by the telemetry hub on the published sample"] = None


_DRIVER_PART = attrgetter(*(f.name for f in fields(TickStatus)))


def service_status(
    status: TickStatus,
    loop: LoopView | None = None,
    rejected: Rejected | None = None,
    io: IoCounts | None = None,
    telemetry: TelemetryCounts | None = None,
) -> ServiceStatus:
    """The driver's status with the service's parts (by position: half the cost of keywords, once a tick)."""
    return ServiceStatus(*_DRIVER_PART(status), loop, rejected, io, telemetry)  # type: ignore[call-arg]
