"""One control tick, pure: read → estimate → supervise → limit → control → write.

``ControlCore.tick`` takes the newest actuator feedback, the newest setpoint and the time (monotonic ns
and the measured period) and returns what to put on the bus plus a status record for telemetry. It never
reads a clock or touches a socket, so the tests run it in virtual time.

The service states and their transitions are tabled once, in docs/driver.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Generic, TypeVar

from tvc.config import Config, ControlConfig
from tvc.control.controller import ControlOutput, TiltController
from tvc.control.feedforward import ActuatorGains, FeedforwardOutput, LoadFeedforward, load_table
from tvc.control.limiter import Limited, TiltLimiter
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
from tvc.faults import FaultAction, FaultKind, SetpointTimeoutAction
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


@dataclass(frozen=True)
class TickOutput:
    group_target_mm: tuple[float, float, float] | None
    controls: tuple[tuple[int, Action], ...]  # (node or GROUP_NODE, action)
    status: TickStatus
    events: tuple[Event, ...]
    param_reads: tuple[tuple[int, ParamId], ...] = ()  # (node, parameter) to read


@dataclass
class _Timers:
    enable_sent_ns: int = -(10**18)
    disable_sent_ns: int = -(10**18)
    estop_sent_ns: int = -(10**18)
    clear_sent_ns: int = -(10**18)
    clears: int = 0
    stop_since_ns: int | None = None


class ControlCore:
    def __init__(self, cfg: Config, node_ids: tuple[int, int, int] | None = None) -> None:
        self.cfg = cfg
        c = cfg.control
        self.nodes = node_ids or cfg.can.node_ids
        self.nominal_period_ns = round(1e9 / c.rate_hz)
        self.kin = Kinematics(cfg.geometry)
        m = c.stroke_margin_mm
        self.ws = Workspace(
            self.kin, replace(cfg.limits, stroke_min_mm=cfg.limits.stroke_min_mm + m, stroke_max_mm=cfg.limits.stroke_max_mm - m)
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
        self._requested: tuple[float, float] | None = None  # the tilt asked for this tick, before any limit
        self._last_limited: Limited | None = None
        self._last_control: ControlOutput | None = None
        # a leg's view is rebuilt only when a new frame replaced the one it shows (feedback 100 Hz, heartbeats 10 Hz)
        self._actuator_views = _Views(_actuator)
        self._heartbeat_views = _Views(_heartbeat)
        self.tilt_max_rad = math.radians(cfg.limits.tilt_max_deg)
        configured = ActuatorGains.configured(cfg.actuator)
        self.gains: list[ActuatorGains] = [configured, configured, configured]
        self._gain_reads_ns = -(10**18)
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
        self._wanted_change: tuple[float, float, int, int, float, float] | None = None  # α, β, when, interval, α̇, β̇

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
        self.cfg = replace(self.cfg, control=control)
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
        controls: list[tuple[int, Action]] = []
        measured = tuple(f.length_mm if f else math.nan for f in inp.feedback)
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
        if self.state != ServiceState.STOPPING and self._estopped_on_the_bus(inp.heartbeat):
            self.estop_latched = True  # someone else e-stopped the actuators
        events += self._fault_events(faults)
        self.faults = faults
        events += self._freshness(now, inp.setpoint)

        if inp.requests.estop:
            self.estop_latched = True
        previous = self.state
        if inp.requests.stop and self.state not in (ServiceState.STOPPING, ServiceState.STOPPED):
            self.state = ServiceState.STOPPING
            self.timers.stop_since_ns = now
        elif self.estop_latched and self.state not in (ServiceState.STOPPING, ServiceState.STOPPED):
            if inp.requests.clear:
                self.estop_latched = False
                controls.append((GROUP_NODE, Action.CLEAR_FAULT))
                self._clear_sent(now)
                self.state = ServiceState.WAITING
            else:
                self.state = ServiceState.ESTOP

        group: tuple[float, float, float] | None = None
        if self.state == ServiceState.ESTOP:
            if now - self.timers.estop_sent_ns >= _REPEAT_NS:
                controls.append((GROUP_NODE, Action.ESTOP))
                self.timers.estop_sent_ns = now
        elif self.state == ServiceState.STOPPING:
            group = self._stopping(now, dt, est, inp, controls)
        elif self.state != ServiceState.STOPPED:
            group = self._run(now, dt, est, measured, faults, inp, controls)  # type: ignore[arg-type]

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
        return TickOutput(group, tuple(controls), status, tuple(events), param_reads)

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
        if not missing or now - self._gain_reads_ns < _GAIN_READ_NS:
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
            if hb is None or hb.stamp_ns <= since_ns + _IN_FLIGHT_NS:
                continue
            if hb.state != FirmwareState.ESTOP:
                self._left_estop.add(leg)
            elif leg in self._left_estop or hb.stamp_ns > since_ns + _CLEAR_GRACE_NS:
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
        old = {(f.kind, f.leg) for f in self.faults}
        new = {(f.kind, f.leg) for f in faults}
        actions = self.cfg.control.fault_actions
        out: list[Event] = [
            FaultRaised(f.kind, f.leg, f.detail, actions.for_kind(f.kind)) for f in faults if (f.kind, f.leg) not in old
        ]
        out += [FaultCleared(k, leg) for k, leg in sorted(old - new, key=lambda kl: (kl[0].value, str(kl[1])))]
        return out

    def _action_for(self, faults: list[Fault]) -> FaultAction | None:
        """Disable wins over hold; a fault that is only reported (``FaultAction.REPORT``) does not act."""
        actions = {self.cfg.control.fault_actions.for_kind(f.kind) for f in faults} - {FaultAction.REPORT}
        if FaultAction.DISABLE in actions:
            return FaultAction.DISABLE
        return FaultAction.HOLD if actions else None

    def _run(
        self,
        now: int,
        dt: float,
        est: Estimate | None,
        measured: tuple[float, float, float],
        faults: list[Fault],
        inp: TickInput,
        controls: list[tuple[int, Action]],
    ) -> tuple[float, float, float] | None:
        action = self._action_for(faults)
        heard = all(f is not None for f in inp.feedback) and all(h is not None for h in inp.heartbeat)
        if self.state == ServiceState.WAITING and (not heard or any(f.kind == FaultKind.SILENT for f in faults)):
            return None  # still waiting for the actuators to be heard: reported, not acted on
        if action is not None:
            return self._faulted(now, action, measured, faults, inp, controls)
        if self.state in (ServiceState.WAITING, ServiceState.HOLD, ServiceState.DISABLED):
            self.state = ServiceState.ENABLING
        if now - self.timers.clear_sent_ns > _RETRY_RESET_FACTOR * self.cfg.control.fault_retry_s * NS_PER_S:
            self.timers.clears = 0
        if self.state == ServiceState.ENABLING:
            states = [f.state for f in inp.feedback]  # type: ignore[union-attr]
            idle = [i for i, s in enumerate(states) if s == FirmwareState.IDLE]
            if idle:
                if now - self.timers.enable_sent_ns >= self.cfg.control.enable_timeout_s * NS_PER_S:
                    controls.extend((self.nodes[i], Action.ENABLE) for i in idle)
                    self.timers.enable_sent_ns = now
                return None
            if all(s in (FirmwareState.ENABLED, FirmwareState.HOLDING) for s in states) and est is not None:
                self.limiter.reset(est.alpha_rad, est.beta_rad)
                self.controller.reset(measured)
                if self.feedforward is not None:
                    self.feedforward.reset(self.limiter.alpha, self.limiter.beta)
                self._wanted_change = None
                self._rate_target = None
                self.state = ServiceState.ACTIVE
            else:
                return None
        return self._track(now, dt, est, inp)

    def _faulted(
        self,
        now: int,
        action: FaultAction,
        measured: tuple[float, float, float],
        faults: list[Fault],
        inp: TickInput,
        controls: list[tuple[int, Action]],
    ) -> tuple[float, float, float] | None:
        if action == FaultAction.DISABLE:
            if self.state != ServiceState.DISABLED or now - self.timers.disable_sent_ns >= _REPEAT_NS * 5:
                controls.append((GROUP_NODE, Action.DISABLE))
                self.timers.disable_sent_ns = now
            self.state = ServiceState.DISABLED
            self.hold_mm = None
            if (
                any(f.kind == FaultKind.ACTUATOR_FAULT for f in faults)
                and self.timers.clears < self.cfg.control.fault_retries
                and now - self.timers.clear_sent_ns >= self.cfg.control.fault_retry_s * NS_PER_S
            ):
                for f in faults:
                    if f.kind == FaultKind.ACTUATOR_FAULT and f.leg is not None:
                        controls.append((self.nodes[f.leg], Action.CLEAR_FAULT))
                self._clear_sent(now)
                self.timers.clears += 1
            return None
        if self.state != ServiceState.HOLD or self.hold_mm is None:
            self.hold_mm = self._hold_lengths(measured)
        self.state = ServiceState.HOLD
        if self.hold_mm is None:
            return None
        self.controller.hold(self.hold_mm)
        return self.hold_mm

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
        if wanted is None:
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
        if w is None or (w[0], w[1]) != wanted:
            rate, interval = (0.0, 0.0), 0
            if w is not None and 0 < now - w[2] <= _EXTRAPOLATE_NS:
                interval = now - w[2]
                rate = ((wanted[0] - w[0]) * NS_PER_S / interval, (wanted[1] - w[1]) * NS_PER_S / interval)
            self._wanted_change = (wanted[0], wanted[1], now, interval, rate[0], rate[1])

    def _extrapolated(self, now: int, wanted: tuple[float, float], ahead_s: float) -> tuple[float, float]:
        """The wanted tilt ``ahead_s`` after now, extrapolated from its last change by at most the stream's own
        interval (a late sample is waited for at the predicted point); a step, or a stream quiet for two of its
        intervals, stays where it is."""
        w = self._wanted_change
        if w is None or (w[0], w[1]) != wanted or w[3] == 0 or now - w[2] >= 2 * w[3]:
            return wanted
        span_s = min((now - w[2]) / NS_PER_S + ahead_s, w[3] / NS_PER_S)
        return wanted[0] + w[4] * span_s, wanted[1] + w[5] * span_s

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

    def _stopping(
        self, now: int, dt: float, est: Estimate | None, inp: TickInput, controls: list[tuple[int, Action]]
    ) -> tuple[float, float, float] | None:
        elapsed = now - (self.timers.stop_since_ns or now)
        limit_ns = self.cfg.control.stop_timeout_s * NS_PER_S
        states = [f.state if f else None for f in inp.feedback]
        neutral_ok = est is not None and all(s in (FirmwareState.ENABLED, FirmwareState.HOLDING) for s in states)
        if neutral_ok and elapsed < 0.6 * limit_ns:
            assert est is not None
            lim = self.limiter.update(0.0, 0.0, dt)
            out = self._control(lim, (0.0, 0.0), est, dt)
            if math.hypot(est.alpha_rad, est.beta_rad) > _NEUTRAL_DONE_RAD or math.hypot(lim.alpha_rad, lim.beta_rad) > 1e-6:
                return out.legs_mm
        if all(s in (FirmwareState.IDLE, FirmwareState.FAULT, FirmwareState.ESTOP, None) for s in states) or elapsed >= limit_ns:
            self.state = ServiceState.STOPPED
            return None
        if now - self.timers.disable_sent_ns >= _REPEAT_NS:
            controls.append((GROUP_NODE, Action.DISABLE))
            self.timers.disable_sent_ns = now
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
