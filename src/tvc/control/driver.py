"""The driver's one step, pure: everything that happens in a control tick, from frames in to frames out.

``Driver.step(StepInput) -> StepOutput`` ingests the frames received since the last step (with their bus
timestamps), applies retuned parameters and the requests (e-stop, clear, stop, tare), ticks the control
core on what the bus knows, turns its output into frames, and does the load monitor's share (one half of its
50 Hz work, when the caller says the step may). It never reads a clock or touches a socket: the service loop,
the virtual-time rig, ``tvc analyze``'s closed loop and the benchmarks all call this same step, and differ
only in where the frames, the setpoints and the time come from (ros2_control's read → update → write).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from tvc.config import Config, ControlConfig
from tvc.control.bus_state import BusState
from tvc.control.cia402_bus import Cia402Bus, EmcyNote, RebootNote
from tvc.control.fouling import LoadMonitor, ResidualMapState, TareResult
from tvc.control.setpoint import Setpoint
from tvc.control.status import Event, Fault, LoadsRecord, ServiceState, TickStatus
from tvc.control.tick import NO_REQUESTS, ControlCore, Requests, TickInput
from tvc.protocol.codec import Action, Codec, ParamId

# a half of the load monitor's work put off this many steps in a row (no slack: a starved or slow computer) is done
# in the next step anyway, so the monitor slows down there instead of stopping
LOADS_DEFER_MAX = 10


@dataclass(frozen=True)
class RxFrame:
    """One received CAN frame: ``stamp_ns`` is when the driver took it (monotonic, for staleness);
    ``bus_time_ns`` the bus's own receive time (SocketCAN's kernel stamp), None where there is none."""

    arbitration_id: int
    data: bytes
    stamp_ns: int
    is_extended_id: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False
    bus_time_ns: int | None = None


@dataclass(frozen=True)
class Retune:
    """Parameters tuned since the last step (the MAVLink parameter protocol): applied before the tick."""

    control: ControlConfig | None = None
    tilt_max_deg: float | None = None


@dataclass(frozen=True)
class LoadsFeed:
    """What the load monitor made since the last step, where it runs off the loop's thread (``Driver(...,
    loads_elsewhere=True)``): its findings now, and at most one record, one tare outcome and one failure each step."""

    findings: tuple[Fault, ...] = ()
    record: LoadsRecord | None = None
    tare: TareResult | None = None
    error: str | None = None


@dataclass(frozen=True)
class StepInput:
    """``loads_share``: the step may do a half of the load monitor's work (the caller has the slack for it); one put
    off ``LOADS_DEFER_MAX`` steps in a row is done anyway. ``loads_feed``: the load monitor's results where it runs
    elsewhere (None: nothing new since the last step)."""

    now_ns: int
    period_ns: int
    frames: tuple[RxFrame, ...] = ()
    setpoint: Setpoint | None = None
    requests: Requests = NO_REQUESTS
    retune: Retune | None = None
    bus_ok: bool = True
    loads_share: bool = True
    adapter_faults: tuple[Fault, ...] = ()  # critical or not, from the service's supervisor (tvc.service.supervise)
    loads_feed: LoadsFeed | None = None


class TareOutcome(Enum):
    STARTED = "tare_started"
    REFUSED = "tare_refused"
    DONE = "tare_done"
    FAILED = "tare_failed"


@dataclass(frozen=True)
class TareNote:
    """What became of a tare request (``reason``: why it was refused or failed, "" otherwise)."""

    outcome: TareOutcome
    reason: str = ""
    result: TareResult | None = None


@dataclass(frozen=True)
class LoadsFailed:
    """The load monitor's half raised (a singular pose): the step went on without it."""

    error: str


Note = TareNote | LoadsFailed | EmcyNote | RebootNote


@dataclass(frozen=True)
class StepOutput:
    """The tick's targets and controls (as ``TickOutput``), the frames that carry them, the status and events,
    the load monitor's record when its half made one, and what the caller should log (``notes``)."""

    group_target_mm: tuple[float, float, float] | None
    controls: tuple[tuple[int, Action], ...]
    param_reads: tuple[tuple[int, ParamId], ...]
    frames: tuple[tuple[int, bytes], ...]
    status: TickStatus
    events: tuple[Event, ...]
    loads: LoadsRecord | None = None
    loads_worked: bool = False  # the load monitor did a half of its work in this step
    loads_deferred: bool = False  # a half was due but the step had no share for it
    notes: tuple[Note, ...] = ()
    loads_tare: bool = False  # the load monitor that runs elsewhere is to start a tare (before this step's status)


class Driver:
    """The control core, what it knows of the bus, and the load monitor (with ``control.load_monitor``).

    ``loads_elsewhere``: the monitor runs outside the step (the service's worker thread, fed the steps' statuses):
    the step takes its findings, record and notes from ``StepInput.loads_feed`` and asks for a tare with
    ``StepOutput.loads_tare``; ``loads`` is None. The step stays a function of its inputs either way. ``reference``:
    the commissioned residual map for the monitor in the step (``LoadMonitor``)."""

    def __init__(
        self, cfg: Config, codec: Codec | None = None, loads_elsewhere: bool = False, reference: ResidualMapState | None = None
    ) -> None:
        self.cfg = cfg
        self.core = ControlCore(cfg)
        self.bus: BusState | Cia402Bus = (
            Cia402Bus(cfg) if cfg.actuators.protocol == "cia402" else BusState(codec or Codec.from_file(), cfg)
        )
        on = cfg.control.load_monitor
        self.loads = LoadMonitor(cfg, reference=reference) if on and not loads_elsewhere else None
        self.loads_elsewhere = on and loads_elsewhere
        self._findings: tuple[Fault, ...] = ()  # the monitor elsewhere's, from its last feed
        self._loads_deferred = 0  # halves put off in a row

    @property
    def state(self) -> ServiceState:
        return self.core.state

    def step(self, inp: StepInput) -> StepOutput:
        ingest = self.bus.ingest
        for f in inp.frames:
            frame_s = None if f.bus_time_ns is None else f.bus_time_ns / 1e9
            ingest(f.arbitration_id, f.data, f.stamp_ns, f.is_extended_id, f.is_error_frame, f.is_remote_frame, frame_s)
        if inp.retune is not None:
            if inp.retune.control is not None:
                self.core.reconfigure(inp.retune.control)
            if inp.retune.tilt_max_deg is not None:
                self.core.set_tilt_max(inp.retune.tilt_max_deg)
        bus = self.bus
        feedback, heartbeat = bus.snapshot()
        monitor = self.loads
        feed = inp.loads_feed
        if feed is not None:
            self._findings = feed.findings
        out = self.core.tick(
            TickInput(
                inp.now_ns,
                inp.period_ns,
                feedback,
                heartbeat,
                inp.setpoint,
                inp.requests,
                inp.bus_ok,
                bus.gains(),
                (self._findings if monitor is None else monitor.findings) + bus.findings(),
                inp.adapter_faults,
            )
        )
        notes: list[Note] = list(bus.take_notes())
        tare_asked = False
        if inp.requests.tare:
            note = self._tare()
            tare_asked = self.loads_elsewhere and note.outcome == TareOutcome.STARTED
            notes.append(note)
        frames = tuple(bus.frames_for(out, inp.now_ns))
        record, worked, deferred = None, False, False
        if monitor is not None:
            if monitor.push(inp.now_ns, out.status):
                if inp.loads_share or self._loads_deferred >= LOADS_DEFER_MAX:
                    worked, self._loads_deferred = True, 0
                    try:
                        record = monitor.step()
                    except Exception as exc:  # a model failure (a singular pose) must never stop the thruster's loop
                        notes.append(LoadsFailed(repr(exc)))
                else:
                    deferred = True
                    self._loads_deferred += 1
            if (tare := monitor.take_tare_result()) is not None:  # made, or failed (moving, or no longer active)
                notes.append(TareNote(TareOutcome.DONE if tare.done else TareOutcome.FAILED, tare.reason, tare))
        elif feed is not None:
            record = feed.record
            if feed.error is not None:
                notes.append(LoadsFailed(feed.error))
            if (tare := feed.tare) is not None:
                notes.append(TareNote(TareOutcome.DONE if tare.done else TareOutcome.FAILED, tare.reason, tare))
        return StepOutput(
            out.group_target_mm,
            out.controls,
            out.param_reads,
            frames,
            out.status,
            out.events,
            record,
            worked,
            deferred,
            tuple(notes),
            tare_asked,
        )

    def _tare(self) -> TareNote:
        """Zero the load monitor's force readings, at rest in the water now: refused when it is off or not active."""
        if self.loads is None and not self.loads_elsewhere:
            return TareNote(TareOutcome.REFUSED, "control.load_monitor is off")
        if self.core.state != ServiceState.ACTIVE:
            return TareNote(TareOutcome.REFUSED, f"the service is {self.core.state.value}, not active")
        if self.loads is not None:
            self.loads.tare()
        return TareNote(TareOutcome.STARTED)
