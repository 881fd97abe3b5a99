"""One control tick, pure: read → estimate → supervise → limit → control → write.

``ControlCore.tick`` takes the newest actuator feedback, the newest setpoint and the time (monotonic ns
and the measured period) and returns what to put on the bus plus a status record for telemetry. It never
reads a clock or touches a socket, so the tests run it in virtual time.

The service states and their transitions are the table in ``tvc.control.modes``; the tick evaluates it with a
``_Tick`` (the tick's facts) and does its actions (``ControlCore._do_*``). docs/driver.md renders the table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Generic, TypeVar

import msgspec

from tvc.config import Config, ControlConfig
from tvc.control.controller import ControlOutput, TiltController
from tvc.control.feedforward import ActuatorGains, FeedforwardOutput, LoadFeedforward, load_table
from tvc.control.limiter import Limited, TiltLimiter
from tvc.control.modes import Do, Modes, Row
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import (
    ActuatorView,
    Estimate,
    EstimateView,
    Event,
    Fault,
    FaultCleared,
    FaultRaised,
    FeedforwardView,
    GainsEvent,
    GainsSource,
    HeartbeatView,
    LimitedView,
    ServiceState,
    SetpointChange,
    SetpointEvent,
    SetpointView,
    StateChanged,
    TickCounters,
    TickStatus,
)
from tvc.control.supervisor import Health, LegFeedback, LegHeartbeat, Legs
from tvc.errors import ForwardKinematicsError, InputError
from tvc.faults import ADAPTER_FAULTS, CRITICAL_ADAPTERS, FaultAction, FaultKind, SetpointTimeoutAction
from tvc.frozen import quick_init
from tvc.mechanism.kinematics import FKSolution, Kinematics
from tvc.mechanism.workspace import Workspace
from tvc.protocol.codec import GROUP_NODE, Action, FirmwareState, ParamId
from tvc.units import NS_PER_S

_REPEAT_NS = 100_000_000  # control frames that must get through are repeated this often
_NEUTRAL_DONE_RAD = math.radians(0.2)
_IN_FLIGHT_NS = 20_000_000  # frames sent before a command took effect may still arrive this long after it
# after a clear, an actuator may report ESTOP until the CLEAR_FAULT reaches it (a busy bus or firmware): that is
# a new e-stop only once it has left ESTOP since the clear, or when it still reports ESTOP this long after (held)
_CLEAR_GRACE_NS = 500_000_000
_RETRY_RESET_FACTOR = 10  # healthy for this many fault_retry_s: the CLEAR_FAULT budget is restored
_GAIN_READ_NS = 1_000_000_000  # ParamRead of the actuators' gains: retried this often ...
_GAIN_READS = 3  # ... this many times, then the configured gains stay
GAIN_PARAMS = (ParamId.KP, ParamId.KI, ParamId.KD)
# a restart (hold, enabling → active) whose setpoint is this close to the estimate starts the trajectory on the
# setpoint: from the estimate the limiter would cover the gap with a doublet of its full acceleration, which the
# load feedforward turns into offsets of several mm, held as long as the next tick is late (docs/faults.md)
RESTART_SNAP_RAD = math.radians(0.25)
_EXTRAPOLATE_NS = 50_000_000  # with the feedforward, setpoint streams changing at least this often are extrapolated
_In = TypeVar("_In")
_View = TypeVar("_View")
_NO_GAINS: tuple[ActuatorGains | None, ActuatorGains | None, ActuatorGains | None] = (None, None, None)


@dataclass(frozen=True)
class Requests:
    estop: bool = False
    clear: bool = False
    stop: bool = False
    tare: bool = False  # for the load monitor (``Driver.step``); the core does not act on it


NO_REQUESTS = Requests()


@quick_init
@dataclass(frozen=True)
class TickInput:
    now_ns: int
    period_ns: int
    feedback: tuple[LegFeedback | None, LegFeedback | None, LegFeedback | None]
    heartbeat: tuple[LegHeartbeat | None, LegHeartbeat | None, LegHeartbeat | None]
    setpoint: Setpoint | None
    requests: Requests = Requests()
    bus_ok: bool = True
    gains: tuple[ActuatorGains | None, ActuatorGains | None, ActuatorGains | None] = _NO_GAINS  # read from each actuator
    findings: tuple[Fault, ...] = ()  # the load monitor's faults (tvc.control.fouling), found between ticks
    adapter_faults: tuple[Fault, ...] = ()  # the service's supervisor's (tvc.service.supervise): adapters dead or wedged


@quick_init
@dataclass(frozen=True)
class TickOutput:
    group_target_mm: tuple[float, float, float] | None
    controls: tuple[tuple[int, Action], ...]  # (node or GROUP_NODE, action)
    status: TickStatus
    events: tuple[Event, ...]
    param_reads: tuple[tuple[int, ParamId], ...] = ()  # (node, parameter) to read


@dataclass
class _Timers:
    """When each repeated control was last sent (None: never), the clears spent, the stop's start."""

    enable_sent_ns: int | None = None
    disable_sent_ns: int | None = None
    estop_sent_ns: int | None = None
    clear_sent_ns: int | None = None
    clears: int = 0
    stop_since_ns: int | None = None


def _due(sent_ns: int | None, now: int, period_ns: float) -> bool:
    """A repeated control is due: never sent, or sent at least ``period_ns`` ago."""
    return sent_ns is None or now - sent_ns >= period_ns


@dataclass(frozen=True, slots=True)
class _WantedChange:
    """The wanted tilt's last change: to what, when, after how long and how fast (for ``_extrapolated``)."""

    alpha_rad: float
    beta_rad: float
    at_ns: int
    interval_ns: int  # 0: a step, or a stream slower than _EXTRAPOLATE_NS
    alpha_rate_rads: float
    beta_rate_rads: float


class ControlCore:
    def __init__(self, cfg: Config, node_ids: tuple[int, int, int] | None = None) -> None:
        self.cfg = cfg
        c = cfg.control
        self.nodes = node_ids or cfg.can.node_ids
        self.nominal_period_ns = round(1e9 / c.rate_hz)
        self.kin = Kinematics(cfg.geometry)
        m = c.stroke_margin_mm
        self.ws = Workspace(
            self.kin,
            msgspec.structs.replace(
                cfg.limits, stroke_min_mm=cfg.limits.stroke_min_mm + m, stroke_max_mm=cfg.limits.stroke_max_mm - m
            ),
        )
        self.limiter = TiltLimiter(self.ws, math.radians(c.tilt_rate_max_deg_s), math.radians(c.tilt_accel_max_deg_s2))
        self.controller = TiltController(self.kin, self.ws, c)
        self.health = Health(c, cfg.limits)
        self.state = ServiceState.WAITING
        self.faults: list[Fault] = []
        self.hold_mm: tuple[float, float, float] | None = None
        self.targets_mm: tuple[float, float, float] | None = None
        self.kinematic_targets_mm: tuple[float, float, float] | None = None  # the last targets without the offsets
        self.fk: FKSolution | None = None
        self.timers = _Timers()
        self._left_estop: set[int] = set()  # legs seen out of ESTOP since the last clear
        self._counts = dict.fromkeys(TickCounters.__dataclass_fields__, 0)  # counted here, published as TickCounters
        self.setpoint_fresh = False
        self._setpoint_seen = False
        self.estop_latched = False
        self._rate_target: tuple[float, float] | None = None
        self._restarted = False  # the next track is the first after a restart (``_snap``)
        self._requested: tuple[float, float] | None = None  # the tilt asked for this tick, before any limit
        self._last_limited: Limited | None = None
        self._last_control: ControlOutput | None = None
        # a leg's view is rebuilt only when a new frame replaced the one it shows (feedback 100 Hz, heartbeats 10 Hz)
        self._actuator_views = _Views(_actuator)
        self._heartbeat_views = _Views(_heartbeat)
        self.tilt_max_rad = math.radians(cfg.limits.tilt_max_deg)
        configured = ActuatorGains.configured(cfg.actuator)
        self.gains: list[ActuatorGains] = [configured, configured, configured]
        self._gain_reads_ns: int | None = None
        self._gain_reads = 0
        self._gains_fallback_reported = False
        self.feedforward = (
            LoadFeedforward(
                load_table(cfg),
                (configured, configured, configured),
                c.feedforward_lead_s,
                math.radians(c.tilt_accel_max_deg_s2),
                c.feedforward_offset_max_mm,
                c.feedforward_step_max_mm,
            )
            if c.load_feedforward
            else None
        )
        self._last_ff: FeedforwardOutput | None = None
        self._kinematic_mm: tuple[float, float, float] | None = None  # the targets without the offsets (health)
        self._last_dt = 1.0 / c.rate_hz
        self._wanted_change: _WantedChange | None = None
        self.modes: Modes[_Tick] = Modes(self._actions())
        self.rows_taken: tuple[Row, ...] = ()  # the table's rows the last tick took, in order

    def _count(self, name: str) -> None:
        self._counts[name] += 1

    @property
    def counters(self) -> TickCounters:
        return TickCounters(**self._counts)

    def set_tilt_max(self, tilt_max_deg: float) -> None:
        """A field tilt limit for the setpoint, at most the configured one (the reachable set is built with that)."""
        self.tilt_max_rad = math.radians(min(tilt_max_deg, self.cfg.limits.tilt_max_deg))

    def reconfigure(self, control: ControlConfig) -> None:
        """Apply tuned control values (from the parameter protocol) between two ticks."""
        self.cfg = msgspec.structs.replace(self.cfg, control=control)
        self.limiter.rate_max = math.radians(control.tilt_rate_max_deg_s)
        self.limiter.accel_max = math.radians(control.tilt_accel_max_deg_s2)
        limit = math.radians(control.correction_max_deg)
        for pid in (self.controller.pid_alpha, self.controller.pid_beta):
            pid.kp, pid.ki, pid.kd, pid.limit = control.kp, control.ki, control.kd, limit
        self.controller.leg_speed_max_mm_s = control.leg_speed_max_mm_s
        self.health.control = control
        if self.feedforward is not None:
            self.feedforward.lead_s = control.feedforward_lead_s
            self.feedforward.accel_max = math.radians(control.tilt_accel_max_deg_s2)
            self.feedforward.offset_max_mm = control.feedforward_offset_max_mm
            self.feedforward.step_max_mm = control.feedforward_step_max_mm

    # ------------------------------------------------------------------ estimate
    def _estimate(self, feedback: tuple[LegFeedback | None, ...]) -> tuple[Estimate | None, str | None]:
        if any(f is None for f in feedback):
            return None, None
        legs = tuple(f.length_mm for f in feedback)  # type: ignore[union-attr]
        try:
            self.fk = self.kin.forward(legs, self.fk.leg_angles_rad if self.fk else None)  # type: ignore[arg-type]
        except (ForwardKinematicsError, InputError) as exc:  # InputError: a length ≤ 0, forged or broken, fits no pose
            self._count("fk_failures")
            self.fk = None
            return None, str(exc)
        p = self.fk.pose
        return Estimate(p.alpha_rad, p.beta_rad, p.gamma_rad, p.p_mm, self.fk.residual_mm), None

    # ------------------------------------------------------------------ tick
    def tick(self, inp: TickInput) -> TickOutput:
        self._count("ticks")
        now = inp.now_ns
        # the measured period, but a late tick integrates at most two nominal periods: a stalled process must
        # not make the PID's integral or the limiter jump (the leg-step limit would then cut it into a step)
        dt = min(max(inp.period_ns, 1), 2 * self.nominal_period_ns) / NS_PER_S
        self._last_dt = dt
        events: list[Event] = []
        fb = inp.feedback
        measured = (
            fb[0].length_mm if fb[0] else math.nan,
            fb[1].length_mm if fb[1] else math.nan,
            fb[2].length_mm if fb[2] else math.nan,
        )
        est, fk_error = self._estimate(inp.feedback)
        tracked = self._kinematic_mm or (self.hold_mm if self.state == ServiceState.HOLD else None)  # sent last tick
        faults = self.health.assess(now, inp.feedback, inp.heartbeat, self._kinematic_mm or self.targets_mm, tracked)
        self._kinematic_mm = None  # set by this tick's control, if it runs
        param_reads = self._gains(now, inp, events)
        if fk_error is not None:
            faults.append(Fault(FaultKind.FK_FAILURE, None, fk_error))
        if not inp.bus_ok:
            faults.append(Fault(FaultKind.BUS_ERROR, None, "sending to the bus fails"))
        faults += inp.findings
        faults += inp.adapter_faults
        if self.state != ServiceState.STOPPING and self._estopped_on_the_bus(inp.heartbeat):
            self.estop_latched = True  # someone else e-stopped the actuators
        events += self._fault_events(faults)
        self.faults = faults
        events += self._freshness(now, inp.setpoint)

        if inp.requests.estop:
            self.estop_latched = True
        previous = self.state
        t = _Tick(self, now, dt, est, measured, faults, inp)
        self.state, self.rows_taken = self.modes.step(self.state, t)
        group = t.target
        if group is not None:
            group = self._inside_stroke(group)
            self.targets_mm = group
            kin = self._kinematic_mm
            lo, hi = self.cfg.limits.stroke_min_mm, self.cfg.limits.stroke_max_mm
            self.kinematic_targets_mm = (
                group if kin is None else (min(hi, max(lo, kin[0])), min(hi, max(lo, kin[1])), min(hi, max(lo, kin[2])))
            )
        if self.state != previous:
            events.append(StateChanged(self.state, previous, tuple(f.kind for f in faults)))
        status = self._status(inp, est, measured, group)
        return TickOutput(group, tuple(t.controls), status, tuple(events), param_reads)

    def _gains(self, now: int, inp: TickInput, events: list[Event]) -> tuple[tuple[int, ParamId], ...]:
        """Adopt the gains the actuators reported; ask the ones that have not (at start, a bounded number of times)."""
        changed = False
        for i, g in enumerate(inp.gains):
            if g is not None and g != self.gains[i]:
                self.gains[i] = g
                changed = True
                events.append(GainsEvent(g.source, i, g.kp, g.ki, g.kd))
        if changed and self.feedforward is not None:
            self.feedforward.set_gains((self.gains[0], self.gains[1], self.gains[2]))
        missing = [
            i
            for i, (g, hb) in enumerate(zip(inp.gains, inp.heartbeat))
            if g is None and hb is not None and hb.state != FirmwareState.BOOT
        ]
        if not missing or (self._gain_reads_ns is not None and now - self._gain_reads_ns < _GAIN_READ_NS):
            return ()
        if self._gain_reads >= _GAIN_READS:
            if not self._gains_fallback_reported:
                self._gains_fallback_reported = True
                events.append(
                    GainsEvent(
                        GainsSource.CONFIGURED,
                        unanswered=tuple(missing),
                        detail=f"legs {', '.join(str(i + 1) for i in missing)} did not answer: the configured gains stay",
                    )
                )
            return ()
        self._gain_reads += 1
        self._gain_reads_ns = now
        return tuple((self.nodes[i], p) for i in missing for p in GAIN_PARAMS)

    def _clear_sent(self, now: int) -> None:
        self.timers.clear_sent_ns = now
        self._left_estop = set()

    def _estopped_on_the_bus(self, heartbeats: Legs[LegHeartbeat]) -> bool:
        """An actuator reports ESTOP that no clear of ours can explain (see ``_CLEAR_GRACE_NS``)."""
        since_ns = self.timers.clear_sent_ns
        for leg, hb in enumerate(heartbeats):
            if hb is None or (since_ns is not None and hb.stamp_ns <= since_ns + _IN_FLIGHT_NS):
                continue
            if hb.state != FirmwareState.ESTOP:
                self._left_estop.add(leg)
            elif leg in self._left_estop or since_ns is None or hb.stamp_ns > since_ns + _CLEAR_GRACE_NS:
                return True
        return False

    def _inside_stroke(self, legs: tuple[float, float, float]) -> tuple[float, float, float]:
        """The last line of defence: no target ever leaves the stroke (a measured overshoot must not leak in)."""
        lo, hi = self.cfg.limits.stroke_min_mm, self.cfg.limits.stroke_max_mm
        inside = tuple(min(hi, max(lo, x)) for x in legs)
        if inside != legs:
            self._count("stroke_clamped")
            kin = self._kinematic_mm
            if kin is None:
                self.controller.hold(inside)  # type: ignore[arg-type]
            else:  # the kinematic part stays the step limit's base; the feedforward's integral follows what is sent
                self.controller.hold(tuple(min(hi, max(lo, x)) for x in kin))  # type: ignore[arg-type]
                if self.feedforward is not None and self._last_ff is not None:
                    sent = tuple(x - k for x, k in zip(inside, kin))
                    self.feedforward.delivered(sent, tuple(x - k for x, k in zip(legs, kin)), self._last_dt)  # type: ignore[arg-type]
        return inside  # type: ignore[return-value]

    def _fault_events(self, faults: list[Fault]) -> list[Event]:
        old = {(f.kind, f.leg, f.adapter) for f in self.faults}
        new = {(f.kind, f.leg, f.adapter) for f in faults}
        out: list[Event] = [
            FaultRaised(f.kind, f.leg, f.detail, self._fault_action(f), f.adapter)
            for f in faults
            if (f.kind, f.leg, f.adapter) not in old
        ]
        out += [
            FaultCleared(k, leg, adapter)
            for k, leg, adapter in sorted(old - new, key=lambda kl: (kl[0].value, str(kl[1]), str(kl[2])))
        ]
        return out

    def _fault_action(self, f: Fault) -> FaultAction:
        """The configured action; an adapter fault of an adapter that is not critical is only reported (the
        service restarts that adapter)."""
        if f.kind in ADAPTER_FAULTS and f.adapter not in CRITICAL_ADAPTERS:
            return FaultAction.REPORT
        return self.cfg.control.fault_actions.for_kind(f.kind)

    def _action_for(self, faults: list[Fault]) -> FaultAction | None:
        """Disable wins over hold; a fault that is only reported (``FaultAction.REPORT``) does not act, nor does one
        that asks for neutral (``FaultAction.NEUTRAL``: the tracking goes to neutral instead, ``_track``)."""
        actions = {self._fault_action(f) for f in faults} - {FaultAction.REPORT, FaultAction.NEUTRAL}
        if FaultAction.DISABLE in actions:
            return FaultAction.DISABLE
        return FaultAction.HOLD if actions else None

    def _hold_lengths(self, measured: tuple[float, float, float]) -> tuple[float, float, float] | None:
        """Where to hold: the last targets (a faulty reading must not move a leg), else plausible measurements."""
        if self.kinematic_targets_mm is not None:  # without the feedforward's offsets: where the legs were sent
            return self.kinematic_targets_mm
        lim = self.cfg.limits
        if all(lim.stroke_min_mm <= m <= lim.stroke_max_mm for m in measured):
            return measured
        return None

    def _freshness(self, now: int, sp: Setpoint | None) -> list[Event]:
        """Is the newest setpoint younger than the timeout? Tracked every tick, whatever the state; the
        changes are events (received, lost, resumed)."""
        timeout_s = self.cfg.control.setpoint_timeout_s
        fresh = sp is not None and now - sp.stamp_ns <= timeout_s * NS_PER_S
        events: list[Event] = []
        if self.setpoint_fresh and not fresh:
            self._count("setpoint_timeouts")
            action = self.cfg.control.fault_actions.setpoint_timeout
            events.append(
                SetpointEvent(SetpointChange.LOST, sp.origin if sp else None, f"no setpoint for {timeout_s:g} s: {action.value}")
            )
        elif fresh and sp is not None and not self.setpoint_fresh:
            kind = SetpointChange.RESUMED if self._setpoint_seen else SetpointChange.RECEIVED
            events.append(SetpointEvent(kind, sp.origin, f"from {sp.origin}"))
            self._setpoint_seen = True
        self.setpoint_fresh = fresh
        return events

    def _wanted(self, now: int, dt: float, sp: Setpoint | None) -> tuple[float, float] | None:
        """The tilt the setpoint asks for, or None when it is stale (neutral or hold per config)."""
        if not self.setpoint_fresh or sp is None:
            self._rate_target = None
            return None
        if sp.mode == SetpointMode.NEUTRAL:
            self._rate_target = None
            return 0.0, 0.0
        if sp.mode == SetpointMode.RATE:
            a0, b0 = self._rate_target or (self.limiter.alpha, self.limiter.beta)
            asked = (a0 + sp.alpha_rate_rads * dt, b0 + sp.beta_rate_rads * dt)
            # a step that would leave the reachable set is not taken: the target stops at the boundary (within
            # one tick's step) and does not slide along it, so an axis that is not commanded does not move
            outside = self.ws.clamp(*asked).clamped or math.hypot(*asked) > self.tilt_max_rad
            self._rate_target = (a0, b0) if outside else asked
            self._requested = asked  # the integrated rate before the limit: what the limit flags compare
            return self._rate_target
        self._rate_target = None
        return sp.alpha_rad, sp.beta_rad

    def _track(self, now: int, dt: float, est: Estimate | None, inp: TickInput) -> tuple[float, float, float] | None:
        if est is None:
            return None
        self._requested = None
        # a rate integrates over the time that really passed (the commanded travel is rate × time), also across a
        # late tick; the limiter below still moves at most its step per tick
        rate_dt = min(max(inp.period_ns, 1) / NS_PER_S, self.cfg.control.setpoint_timeout_s)
        wanted = self._wanted(now, rate_dt, inp.setpoint)
        if any(self._fault_action(f) == FaultAction.NEUTRAL for f in self.faults):
            wanted = (0.0, 0.0)  # a critical adapter is lost: neutral, smoothly, whatever the setpoint says
            self._rate_target = None
        elif wanted is None:
            if self.cfg.control.fault_actions.setpoint_timeout == SetpointTimeoutAction.HOLD:
                wanted = (self.limiter.alpha, self.limiter.beta)
            else:
                wanted = (0.0, 0.0)
        requested = self._requested or wanted
        self._requested = requested
        wanted = self._within_tilt_max(wanted)
        target = wanted
        if self._feedforward_on():
            # a stream slower than the tick, held between its samples, makes the limiter's path (and so the
            # model's forces) jerk at the stream's rate: it is extrapolated to now from its last change instead
            self._note_wanted(now, wanted)
            target = self._within_tilt_max(self._extrapolated(now, wanted, 0.0))
        if self._restarted:
            self._restarted = False
            self._snap(target)
        lim = self.limiter.update(target[0], target[1], dt)
        if requested != wanted and not lim.at_limit:
            lim = replace(lim, at_limit=True)  # a rate setpoint ran into the boundary, or the field's tilt limit
        out = self._control(lim, self._extrapolated(now, wanted, dt), est, dt)
        self._last_limited = lim
        self._last_control = out
        if lim.at_limit:
            self._count("clamped_ticks")
        if out.leg_step_limited:
            self._count("leg_step_limited")
        return out.legs_mm

    def _within_tilt_max(self, wanted: tuple[float, float]) -> tuple[float, float]:
        """The field's tilt limit: beyond it, scaled back along its direction (the limiter approaches it at its rates)."""
        rho = math.hypot(*wanted)
        if rho > self.tilt_max_rad:
            return wanted[0] * self.tilt_max_rad / rho, wanted[1] * self.tilt_max_rad / rho
        return wanted

    def _feedforward_on(self) -> bool:
        return self.feedforward is not None and self.cfg.control.load_feedforward

    def _note_wanted(self, now: int, wanted: tuple[float, float]) -> None:
        """Track the wanted tilt's changes: when, how often, how fast (for ``_extrapolated``)."""
        w = self._wanted_change
        if w is None or (w.alpha_rad, w.beta_rad) != wanted:
            rate, interval = (0.0, 0.0), 0
            if w is not None and 0 < now - w.at_ns <= _EXTRAPOLATE_NS:
                interval = now - w.at_ns
                rate = ((wanted[0] - w.alpha_rad) * NS_PER_S / interval, (wanted[1] - w.beta_rad) * NS_PER_S / interval)
            self._wanted_change = _WantedChange(wanted[0], wanted[1], now, interval, rate[0], rate[1])

    def _extrapolated(self, now: int, wanted: tuple[float, float], ahead_s: float) -> tuple[float, float]:
        """The wanted tilt ``ahead_s`` after now, extrapolated from its last change by at most the stream's own
        interval (a late sample is waited for at the predicted point); a step, or a stream quiet for two of its
        intervals, stays where it is."""
        w = self._wanted_change
        if w is None or (w.alpha_rad, w.beta_rad) != wanted or w.interval_ns == 0 or now - w.at_ns >= 2 * w.interval_ns:
            return wanted
        span_s = min((now - w.at_ns) / NS_PER_S + ahead_s, w.interval_ns / NS_PER_S)
        return wanted[0] + w.alpha_rate_rads * span_s, wanted[1] + w.beta_rate_rads * span_s

    def _control(self, lim: Limited, wanted: tuple[float, float], est: Estimate, dt: float) -> ControlOutput:
        """The tilt controller on the limited setpoint, with the load feedforward's offsets when it is on
        (``wanted``: what the limiter approaches next, for its peek at the coming period's speed and acceleration)."""
        ff = self.feedforward
        if ff is None or not self._feedforward_on():
            self._last_ff = None
            out = self.controller.update(lim.alpha_rad, lim.beta_rad, est.alpha_rad, est.beta_rad, dt)
        else:
            nxt = self.limiter.peek(wanted[0], wanted[1], dt)
            rates = (lim.alpha_rate_rads, lim.beta_rate_rads)
            self._last_ff = f = ff.update(lim.alpha_rad, lim.beta_rad, (nxt.alpha_rate_rads, nxt.beta_rate_rads), dt)
            # the model carries the motion: the PID's integral learns what it gets wrong while the setpoint rests
            # (in motion it would integrate the reading's delay and overshoot when the setpoint stops)
            resting = rates == (0.0, 0.0) and (nxt.alpha_rate_rads, nxt.beta_rate_rads) == (0.0, 0.0)
            out = self.controller.update(lim.alpha_rad, lim.beta_rad, est.alpha_rad, est.beta_rad, dt, f.offsets_mm, resting)
        self._kinematic_mm = out.kinematic_mm
        return out

    # ------------------------------------------------------------------ the table's actions (tvc.control.modes.Do)
    def _actions(self) -> dict[Do, Callable[[_Tick], None]]:
        return {
            Do.START_STOP: self._do_start_stop,
            Do.CLEAR: self._do_clear,
            Do.REPEAT_ESTOP: self._do_repeat_estop,
            Do.DISABLE: self._do_disable,
            Do.REPEAT_DISABLE: self._do_repeat_disable,
            Do.FORGET_HOLD: self._do_forget_hold,
            Do.RETRY_CLEAR: self._do_retry_clear,
            Do.PICK_HOLD: self._do_pick_hold,
            Do.HOLD: self._do_hold,
            Do.ENABLE: self._do_enable,
            Do.RESTORE_CLEARS: self._do_restore_clears,
            Do.RESTART: self._do_restart,
            Do.TRACK: self._do_track,
            Do.NEUTRAL: self._do_neutral,
            Do.REPEAT_DISABLE_STOP: self._do_repeat_disable_stop,
        }

    def _do_start_stop(self, t: _Tick) -> None:
        self.timers.stop_since_ns = t.now

    def _do_clear(self, t: _Tick) -> None:
        self.estop_latched = t.estop_latched = False
        t.controls.append((GROUP_NODE, Action.CLEAR_FAULT))
        self._clear_sent(t.now)

    def _do_repeat_estop(self, t: _Tick) -> None:
        if _due(self.timers.estop_sent_ns, t.now, _REPEAT_NS):
            t.controls.append((GROUP_NODE, Action.ESTOP))
            self.timers.estop_sent_ns = t.now

    def _do_disable(self, t: _Tick) -> None:
        t.controls.append((GROUP_NODE, Action.DISABLE))
        self.timers.disable_sent_ns = t.now

    def _do_repeat_disable(self, t: _Tick) -> None:
        if _due(self.timers.disable_sent_ns, t.now, 5 * _REPEAT_NS):
            self._do_disable(t)

    def _do_repeat_disable_stop(self, t: _Tick) -> None:
        if _due(self.timers.disable_sent_ns, t.now, _REPEAT_NS):
            self._do_disable(t)

    def _do_forget_hold(self, t: _Tick) -> None:
        self.hold_mm = None

    def _do_retry_clear(self, t: _Tick) -> None:
        c = self.cfg.control
        jammed = [f.leg for f in t.faults if f.kind == FaultKind.ACTUATOR_FAULT]
        if jammed and self.timers.clears < c.fault_retries and _due(self.timers.clear_sent_ns, t.now, c.fault_retry_s * NS_PER_S):
            t.controls.extend((self.nodes[leg], Action.CLEAR_FAULT) for leg in jammed if leg is not None)
            self._clear_sent(t.now)
            self.timers.clears += 1

    def _do_restore_clears(self, t: _Tick) -> None:
        since_ns = self.timers.clear_sent_ns
        if since_ns is None or t.now - since_ns > _RETRY_RESET_FACTOR * self.cfg.control.fault_retry_s * NS_PER_S:
            self.timers.clears = 0

    def _do_pick_hold(self, t: _Tick) -> None:
        self.hold_mm = self._hold_lengths(t.measured)

    def _do_hold(self, t: _Tick) -> None:
        if self.hold_mm is None:
            self.hold_mm = self._hold_lengths(t.measured)
        if self.hold_mm is not None:
            self.controller.hold(self.hold_mm)
            t.target = self.hold_mm

    def _do_enable(self, t: _Tick) -> None:
        if _due(self.timers.enable_sent_ns, t.now, self.cfg.control.enable_timeout_s * NS_PER_S):
            t.controls.extend((self.nodes[i], Action.ENABLE) for i, s in enumerate(t.legs) if s == FirmwareState.IDLE)
            self.timers.enable_sent_ns = t.now

    def _do_restart(self, t: _Tick) -> None:
        assert t.est is not None  # the row's condition: the pose is known
        self.limiter.reset(t.est.alpha_rad, t.est.beta_rad)
        self.controller.reset(t.measured)
        if self.feedforward is not None:
            self.feedforward.reset(self.limiter.alpha, self.limiter.beta)
        self._wanted_change = None
        self._rate_target = None
        self._restarted = True

    def _snap(self, target: tuple[float, float]) -> None:
        """The first tick after a restart: a setpoint within ``RESTART_SNAP_RAD`` of where the limiter starts is
        where it starts (the PID takes the small error; the legs' step limit spreads the kinematic target's change)."""
        want = self.ws.clamp(target[0], target[1])
        if math.hypot(want.alpha_rad - self.limiter.alpha, want.beta_rad - self.limiter.beta) <= RESTART_SNAP_RAD:
            self.limiter.reset(want.alpha_rad, want.beta_rad)
            if self.feedforward is not None:
                self.feedforward.reset(want.alpha_rad, want.beta_rad)

    def _do_track(self, t: _Tick) -> None:
        t.target = self._track(t.now, t.dt, t.est, t.inp)

    def _do_neutral(self, t: _Tick) -> None:
        t.target = t.neutral_legs_mm

    def _toward_neutral(self, t: _Tick) -> tuple[float, float, float] | None:
        """The stop's step toward neutral, taken while all actuators are ENABLED or HOLDING, the pose is known and
        less than 0.6 ``stop_timeout_s`` has passed: its targets, or None once neutral is reached (or no step)."""
        est = t.est
        if est is None or t.stop_elapsed_ns >= 0.6 * self.cfg.control.stop_timeout_s * NS_PER_S:
            return None
        if not all(s in (FirmwareState.ENABLED, FirmwareState.HOLDING) for s in t.legs):
            return None
        lim = self.limiter.update(0.0, 0.0, t.dt)
        out = self._control(lim, (0.0, 0.0), est, t.dt)
        if math.hypot(est.alpha_rad, est.beta_rad) > _NEUTRAL_DONE_RAD or math.hypot(lim.alpha_rad, lim.beta_rad) > 1e-6:
            return out.legs_mm
        return None

    # ------------------------------------------------------------------ status
    def _status(
        self, inp: TickInput, est: Estimate | None, measured: tuple[float, ...], group: tuple[float, float, float] | None
    ) -> TickStatus:
        sp = inp.setpoint
        lim, ctl = self._last_limited, self._last_control
        active = self.state == ServiceState.ACTIVE
        fb = inp.feedback
        return TickStatus(
            state=self.state,
            faults=tuple(self.faults),
            setpoint_fresh=self.setpoint_fresh,
            setpoint_timeout_s=self.cfg.control.setpoint_timeout_s,
            tilt_max_deg=math.degrees(self.tilt_max_rad),
            actuators=self._actuator_views.of(fb),
            heartbeats=self._heartbeat_views.of(inp.heartbeat),
            counters=self.counters,
            setpoint=None
            if sp is None
            else SetpointView(
                sp.mode.value,
                sp.origin,
                math.degrees(sp.alpha_rad),
                math.degrees(sp.beta_rad),
                (inp.now_ns - sp.stamp_ns) / NS_PER_S,
            ),
            limited=None
            if lim is None or not active
            else LimitedView(
                math.degrees(lim.alpha_rad),
                math.degrees(lim.beta_rad),
                lim.at_limit,
                lim.rate_limited,
                _deg2(self._requested or (0.0, 0.0)),
            ),
            correction_deg=None if ctl is None or not active else _deg2((ctl.correction_alpha_rad, ctl.correction_beta_rad)),
            feedforward=None
            if self._last_ff is None or not active or group is None or self._kinematic_mm is None
            else FeedforwardView(
                (group[0] - self._kinematic_mm[0], group[1] - self._kinematic_mm[1], group[2] - self._kinematic_mm[2]),
                self._last_ff.force_pred_n,
                (self.gains[0].source, self.gains[1].source, self.gains[2].source),
            ),
            estimate=None
            if est is None
            else EstimateView(
                math.degrees(est.alpha_rad), math.degrees(est.beta_rad), math.degrees(est.gamma_rad), est.p_mm, est.residual_mm
            ),
            legs_target_mm=group,
            legs_measured_mm=None if fb[0] is None or fb[1] is None or fb[2] is None else (measured[0], measured[1], measured[2]),
            forces_n=None if fb[0] is None or fb[1] is None or fb[2] is None else (fb[0].force_n, fb[1].force_n, fb[2].force_n),
        )


class _Tick:
    """One tick's facts for the table's conditions (``tvc.control.modes.Facts``) and what its actions send."""

    __slots__ = (
        "_neutral_mm", "_neutral_taken", "clear_requested", "controls", "core", "dt", "est", "estop_latched",
        "fault_action", "faults", "inp", "measured", "now", "pose_known", "stop_requested", "target",
    )  # fmt: skip

    def __init__(
        self,
        core: ControlCore,
        now: int,
        dt: float,
        est: Estimate | None,
        measured: tuple[float, float, float],
        faults: list[Fault],
        inp: TickInput,
    ) -> None:
        self.core = core
        self.now = now
        self.dt = dt
        self.est = est
        self.measured = measured
        self.faults = faults
        self.inp = inp
        self.stop_requested = inp.requests.stop
        self.clear_requested = inp.requests.clear
        self.estop_latched = core.estop_latched  # a clear (ControlCore._do_clear) unlatches both
        self.fault_action = core._action_for(faults) if faults else None
        self.pose_known = est is not None
        self.controls: list[tuple[int, Action]] = []
        self.target: tuple[float, float, float] | None = None
        self._neutral_taken = False
        self._neutral_mm: tuple[float, float, float] | None = None

    @property
    def heard(self) -> bool:
        fb, hb = self.inp.feedback, self.inp.heartbeat
        return all(f is not None for f in fb) and all(h is not None for h in hb)

    @property
    def silent(self) -> bool:
        return any(f.kind == FaultKind.SILENT for f in self.faults)

    @property
    def legs(self) -> tuple[FirmwareState | None, FirmwareState | None, FirmwareState | None]:
        fb = self.inp.feedback
        return (fb[0].state if fb[0] else None, fb[1].state if fb[1] else None, fb[2].state if fb[2] else None)

    @property
    def stop_elapsed_ns(self) -> int:
        since_ns = self.core.timers.stop_since_ns
        return 0 if since_ns is None else self.now - since_ns

    @property
    def stop_timed_out(self) -> bool:
        return self.stop_elapsed_ns >= self.core.cfg.control.stop_timeout_s * NS_PER_S

    @property
    def neutral_pending(self) -> bool:
        return self.neutral_legs_mm is not None

    @property
    def neutral_legs_mm(self) -> tuple[float, float, float] | None:
        """The stop's step toward neutral (``ControlCore._toward_neutral``), taken once in a tick."""
        if not self._neutral_taken:
            self._neutral_taken = True
            self._neutral_mm = self.core._toward_neutral(self)
        return self._neutral_mm


class _Views(Generic[_In, _View]):
    """Each leg's status view of its newest record, built again only when that record changes."""

    def __init__(self, build: Callable[[int, _In | None], _View]) -> None:
        self.build = build
        self.seen: list[_In | None] = [None, None, None]
        self.views = [build(0, None), build(1, None), build(2, None)]

    def of(self, records: Legs[_In]) -> tuple[_View, _View, _View]:
        for leg, r in enumerate(records):
            if r is not self.seen[leg]:
                self.seen[leg] = r
                self.views[leg] = self.build(leg, r)
        return (self.views[0], self.views[1], self.views[2])


def _deg2(rad: tuple[float, float]) -> tuple[float, float]:
    return math.degrees(rad[0]), math.degrees(rad[1])


def _actuator(leg: int, f: LegFeedback | None) -> ActuatorView:
    if f is None:
        return ActuatorView(leg, False)
    return ActuatorView(leg, True, f.state, int(f.flags), f.counter, f.length_mm, f.force_n)


def _heartbeat(leg: int, h: LegHeartbeat | None) -> HeartbeatView:
    if h is None:
        return HeartbeatView(leg, False)
    return HeartbeatView(leg, True, h.state, int(h.error_flags), h.rejected_frames)
