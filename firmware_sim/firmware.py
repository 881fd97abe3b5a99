"""One actuator's firmware: state machine, command watchdog, PID, length sensor and faults. Pure.

Time comes in as monotonic nanoseconds; nothing here reads a clock or touches a bus. The firmware
reacts to decoded protocol messages (``handle``) and, every physics step, turns its state into a
``LegCommand`` for the plant (``command``) and produces the frames it sends (``outgoing``).

States (protocol document): BOOT → IDLE after ``boot_time_s``; IDLE ⇄ ENABLED by ENABLE/DISABLE;
ENABLED → HOLDING when no target arrives for the watchdog timeout, back to ENABLED on the next target;
a fault-class error (sensor, jam) → FAULT; ESTOP from anywhere; CLEAR_FAULT → IDLE. Only ENABLED and
HOLDING drive the motor; every other state engages the brake.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_sim.plant import LegCommand
from tvc.config import Config
from tvc.protocol.codec import (
    FAULT_CLASS,
    PROTOCOL_VERSION,
    Action,
    Control,
    ErrorFlag,
    FaultMode,
    Feedback,
    FeedbackFlag,
    FirmwareState,
    GroupTarget,
    Heartbeat,
    Message,
    ParamAnswer,
    ParamId,
    ParamRead,
    ParamStatus,
    ParamWrite,
    SimFault,
    Target,
)
from tvc.units import NS_PER_S

FIRMWARE_VERSION = 1.0
_JAM_DETECT_S = 0.2
_SPIKE_PERIOD_S = 0.5  # a spiking sensor: a burst every 0.5 s ...
_SPIKE_LENGTH_S = 0.01  # ... lasting 10 ms
_SENSOR_JUMP_MM = 5.0
_SENSOR_RANGE_MARGIN_MM = 5.0
# the per-step paths test flags as plain ints: an IntFlag operation is a Python-level call (about 0.5 µs)
_DRIVING = frozenset((FirmwareState.ENABLED, FirmwareState.HOLDING))
_FORCE_LIMIT, _SENSOR_FAULT, _END_STOP = int(ErrorFlag.FORCE_LIMIT), int(ErrorFlag.SENSOR_FAULT), int(ErrorFlag.END_STOP)
_FEEDBACK_FLAGS = {v: FeedbackFlag(v) for v in range(1 << 4)}
_ERROR, _WATCHDOG, _AT_LIMIT, _SENSOR = (
    int(f) for f in (FeedbackFlag.ERROR, FeedbackFlag.WATCHDOG, FeedbackFlag.AT_LIMIT, FeedbackFlag.SENSOR)
)
_KP, _KI, _KD, _FORCE_LIMIT_N = ParamId.KP, ParamId.KI, ParamId.KD, ParamId.FORCE_LIMIT_N
_WATCHDOG_MS, _FEEDBACK_HZ = ParamId.WATCHDOG_TIMEOUT_MS, ParamId.FEEDBACK_RATE_HZ
_STROKE_MIN, _STROKE_MAX = ParamId.STROKE_MIN_MM, ParamId.STROKE_MAX_MM


@dataclass(frozen=True)
class ParamSpec:
    lo: float
    hi: float
    read_only: bool = False


@dataclass
class Faults:
    silent: bool = False
    stuck_mm: float | None = None
    drift_mm_s: float = 0.0
    spike_mm: float = 0.0
    jammed: bool = False
    stall_limit_n: float | None = None
    corrupt_probability: float = 0.0
    feedback_delay_ms: float = 0.0


@dataclass
class _Sensor:
    """Length sensor: sampling, resolution, noise, bias, latency, and the injected sensor faults."""

    resolution_mm: float
    noise_mm: float
    bias_mm: float
    period_ns: int
    latency_ns: int
    rng: np.random.Generator
    samples: deque = field(default_factory=deque)
    next_ns: int = 0
    drift_mm: float = 0.0
    last_spike_ns: int = 0
    _noise: list[float] = field(default_factory=list)

    def _next_noise(self) -> float:
        # drawn in batches: one Generator call per sample costs a lock each, which is slow in some kernels (UML)
        if not self._noise:
            self._noise = self.rng.normal(0.0, self.noise_mm, 4096).tolist()
        return self._noise.pop()

    def sample(self, now_ns: int, true_mm: float, faults: Faults, dt_s: float) -> None:
        self.drift_mm += faults.drift_mm_s * dt_s
        if now_ns < self.next_ns:
            return
        self.next_ns = now_ns + self.period_ns
        value = true_mm + self.bias_mm + self.drift_mm + (self._next_noise() if self.noise_mm else 0.0)
        if faults.spike_mm:
            if now_ns - self.last_spike_ns >= _SPIKE_PERIOD_S * NS_PER_S:
                self.last_spike_ns = now_ns
            if now_ns - self.last_spike_ns < _SPIKE_LENGTH_S * NS_PER_S:
                value += faults.spike_mm
        if faults.stuck_mm is not None:
            value = faults.stuck_mm
        if self.resolution_mm > 0:
            value = round(value / self.resolution_mm) * self.resolution_mm
        self.samples.append((now_ns, value))
        while len(self.samples) > 1 and self.samples[1][0] <= now_ns - self.latency_ns:
            self.samples.popleft()

    def reading(self) -> float:
        return self.samples[0][1]


class ActuatorFirmware:
    def __init__(self, cfg: Config, leg_index: int, node_id: int, rng: np.random.Generator, now_ns: int = 0) -> None:
        self.cfg = cfg
        self._brake_on_watchdog = cfg.sim.watchdog_action == "brake"
        self._command = LegCommand()
        self.leg = leg_index
        self.node = node_id
        self.rng = rng
        self.faults = Faults()
        sim = cfg.sim
        self.sensor = _Sensor(
            sim.sensor_resolution_mm,
            sim.sensor_noise_mm,
            sim.sensor_bias_mm[leg_index],
            int(NS_PER_S / sim.sensor_rate_hz),
            int(sim.sensor_latency_ms * 1e6),
            rng,
        )
        self.force_bias_n = sim.mismatch.force_bias_n[leg_index]
        self.force_noise_n = sim.mismatch.force_noise_n
        self._force_noise: list[float] = []
        self.specs = {
            ParamId.KP: ParamSpec(0.0, 1e7),
            ParamId.KI: ParamSpec(0.0, 1e7),
            ParamId.KD: ParamSpec(0.0, 1e6),
            ParamId.FORCE_LIMIT_N: ParamSpec(1.0, 1e5),
            ParamId.STROKE_MIN_MM: ParamSpec(cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm),
            ParamId.STROKE_MAX_MM: ParamSpec(cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm),
            ParamId.FEEDBACK_RATE_HZ: ParamSpec(1.0, 2000.0),
            ParamId.WATCHDOG_TIMEOUT_MS: ParamSpec(10.0, 60000.0),
            ParamId.HOME_LENGTH_MM: ParamSpec(0.0, 1048.0),
            ParamId.MAX_VELOCITY_MM_S: ParamSpec(1.0, 10000.0),
            ParamId.PROTOCOL_VERSION: ParamSpec(0, 15, True),
            ParamId.FIRMWARE_VERSION: ParamSpec(0, 1e6, True),
        }
        self._power_up(now_ns)

    # ------------------------------------------------------------------ lifecycle
    def _power_up(self, now_ns: int) -> None:
        a, sim = self.cfg.actuator, self.cfg.sim
        self.params = {
            ParamId.KP: a.pid_p,
            ParamId.KI: a.pid_i,
            ParamId.KD: a.pid_d,
            ParamId.FORCE_LIMIT_N: sim.force_limit_n,
            ParamId.STROKE_MIN_MM: self.cfg.limits.stroke_min_mm,
            ParamId.STROKE_MAX_MM: self.cfg.limits.stroke_max_mm,
            ParamId.FEEDBACK_RATE_HZ: sim.feedback_rate_hz,
            ParamId.WATCHDOG_TIMEOUT_MS: float(sim.watchdog_timeout_ms),
            ParamId.HOME_LENGTH_MM: 0.0,
            ParamId.MAX_VELOCITY_MM_S: sim.max_velocity_mm_s,
            ParamId.PROTOCOL_VERSION: float(PROTOCOL_VERSION),
            ParamId.FIRMWARE_VERSION: FIRMWARE_VERSION,
        }
        self.state = FirmwareState.BOOT
        self.boot_ns = now_ns
        self.errors = ErrorFlag(0)
        self.rejected = 0
        self.target_mm = math.nan
        self.counter = 0
        self.last_target_ns = now_ns
        self.integral = 0.0
        self.offset_mm = 0.0
        self.force_cmd_n = 0.0
        self.saturated_since_ns: int | None = None
        self.last_reading_mm: float | None = None
        self.pending: list[Message] = []
        self.feedback_due = False
        self.next_feedback_ns = now_ns
        self.next_heartbeat_ns = now_ns
        self.delayed: deque[tuple[int, Message]] = deque()

    def _reject(self, flag: ErrorFlag) -> None:
        self.errors |= flag
        self.rejected = (self.rejected + 1) & 0xFF

    @property
    def reading_mm(self) -> float:
        return self.sensor.reading() + self.offset_mm

    @property
    def driving(self) -> bool:
        return self.state in _DRIVING

    # ------------------------------------------------------------------ inputs
    def handle(self, msg: Message, now_ns: int, holding_force_n: float) -> None:
        if isinstance(msg, SimFault):  # the injection channel is out of band: heard even by a "silent" node
            self.inject(msg.mode, msg.value, now_ns)
            return
        if self.faults.silent:
            return
        if self.state == FirmwareState.BOOT:  # booting, a node hears only the e-stop (and keeps it after boot)
            if isinstance(msg, Control) and msg.action == Action.ESTOP:
                self._control(msg.action, msg.argument, now_ns, holding_force_n)
            return
        if isinstance(msg, (Target, GroupTarget)):
            length = msg.length_mm if isinstance(msg, Target) else msg.lengths_mm[self.leg]
            self._target(length, msg.counter, now_ns)
        elif isinstance(msg, Control):
            self._control(msg.action, msg.argument, now_ns, holding_force_n)
        elif isinstance(msg, ParamRead):
            self._param_read(msg.param)
        elif isinstance(msg, ParamWrite):
            self._param_write(msg.param, msg.value)
        else:  # frames only the firmware sends (feedback, heartbeat, answers) are not commands
            self._reject(ErrorFlag.UNKNOWN_COMMAND)

    def bad_frame(self, reason: str) -> None:
        """A frame addressed to this node that does not fit the protocol."""
        if not self.faults.silent and self.state != FirmwareState.BOOT:
            self._reject(ErrorFlag.BAD_FRAME if reason == "bad_length" else ErrorFlag.UNKNOWN_COMMAND)

    def _target(self, length_mm: float, counter: int, now_ns: int) -> None:
        if not self.driving:
            self._reject(ErrorFlag.NOT_ENABLED)
            return
        if not self.params[ParamId.STROKE_MIN_MM] <= length_mm <= self.params[ParamId.STROKE_MAX_MM]:
            self._reject(ErrorFlag.TARGET_OUT_OF_STROKE)
            return
        self.target_mm = length_mm
        self.counter = counter & 0xF
        self.last_target_ns = now_ns
        self.state = FirmwareState.ENABLED
        self.feedback_due = True

    def _control(self, action: Action, argument: int, now_ns: int, holding_force_n: float) -> None:
        if action == Action.ESTOP:
            self.state = FirmwareState.ESTOP
            self.errors |= ErrorFlag.ESTOP
        elif action == Action.ENABLE:
            if self.state != FirmwareState.IDLE:
                if not self.driving:
                    self._reject(ErrorFlag.NOT_ENABLED)
                return
            self.state = FirmwareState.ENABLED
            self.target_mm = self.reading_mm
            self.last_target_ns = now_ns
            ki = self.params[ParamId.KI]
            self.integral = holding_force_n / ki if ki > 0 else 0.0  # bumpless: the brake's load goes to the motor
        elif action == Action.DISABLE:
            if self.driving:
                self.state = FirmwareState.IDLE
        elif action == Action.CLEAR_FAULT:
            self.errors = ErrorFlag(0)
            self.saturated_since_ns = None
            if self.state in (FirmwareState.FAULT, FirmwareState.ESTOP):
                self.state = FirmwareState.IDLE
        elif action == Action.HOME:
            if self.state != FirmwareState.IDLE or self.params[ParamId.HOME_LENGTH_MM] <= 0.0:
                self._reject(ErrorFlag.PARAM_REJECTED)
                return
            self.offset_mm += self.params[ParamId.HOME_LENGTH_MM] - self.reading_mm
        elif action == Action.SET_WATCHDOG:
            spec = self.specs[ParamId.WATCHDOG_TIMEOUT_MS]
            if not spec.lo <= argument <= spec.hi:
                self._reject(ErrorFlag.PARAM_REJECTED)
                return
            self.params[ParamId.WATCHDOG_TIMEOUT_MS] = float(argument)
        elif action == Action.REBOOT:
            self._power_up(now_ns)
            self.errors |= ErrorFlag.REBOOTED

    def _param_read(self, pid: int) -> None:
        if pid not in self.params:
            self._reject(ErrorFlag.PARAM_REJECTED)
            self.pending.append(ParamAnswer(self.node, pid, ParamStatus.UNKNOWN_PARAM, 0.0))
            return
        self.pending.append(ParamAnswer(self.node, pid, ParamStatus.OK, float(self.params[ParamId(pid)])))

    def _param_write(self, pid: int, value: float) -> None:
        if pid not in self.params:
            self._reject(ErrorFlag.PARAM_REJECTED)
            self.pending.append(ParamAnswer(self.node, pid, ParamStatus.UNKNOWN_PARAM, 0.0))
            return
        key = ParamId(pid)
        spec = self.specs[key]
        status = ParamStatus.OK
        if spec.read_only:
            status = ParamStatus.READ_ONLY
        elif not (math.isfinite(value) and spec.lo <= value <= spec.hi):
            status = ParamStatus.OUT_OF_RANGE
        elif key in (ParamId.STROKE_MIN_MM, ParamId.STROKE_MAX_MM) and self.driving:
            status = ParamStatus.NOT_ALLOWED_IN_STATE
        if status == ParamStatus.OK:
            self.params[key] = value
        else:
            self._reject(ErrorFlag.PARAM_REJECTED)
        self.pending.append(ParamAnswer(self.node, pid, status, float(self.params[key])))

    def inject(self, mode: FaultMode, value: float, now_ns: int) -> None:
        f = self.faults
        if mode == FaultMode.NONE:
            self.faults = Faults()
            self.sensor.drift_mm = 0.0
        elif mode == FaultMode.SILENT:
            f.silent = True
        elif mode == FaultMode.SENSOR_STUCK:
            f.stuck_mm = self.sensor.reading()
        elif mode == FaultMode.SENSOR_DRIFT:
            f.drift_mm_s = value
        elif mode == FaultMode.SENSOR_SPIKE:
            f.spike_mm = value
        elif mode == FaultMode.JAM:
            f.jammed = True
        elif mode == FaultMode.STALL:
            f.stall_limit_n = value
        elif mode == FaultMode.CORRUPT_FRAMES:
            f.corrupt_probability = min(max(value, 0.0), 1.0)
        elif mode == FaultMode.DELAY_FEEDBACK:
            f.feedback_delay_ms = max(value, 0.0)
        elif mode == FaultMode.REBOOT:
            self._power_up(now_ns)
            self.errors |= ErrorFlag.REBOOTED

    # ------------------------------------------------------------------ every physics step
    def sense(self, now_ns: int, true_mm: float, dt_s: float) -> None:
        self.sensor.sample(now_ns, true_mm, self.faults, dt_s)
        reading = self.reading_mm
        lo = self.params[_STROKE_MIN] - _SENSOR_RANGE_MARGIN_MM
        hi = self.params[_STROKE_MAX] + _SENSOR_RANGE_MARGIN_MM
        jumped = self.last_reading_mm is not None and abs(reading - self.last_reading_mm) > _SENSOR_JUMP_MM
        self.last_reading_mm = reading
        if self.state != FirmwareState.BOOT and (jumped or not lo <= reading <= hi):
            self._fault(ErrorFlag.SENSOR_FAULT)

    def _fault(self, flag: ErrorFlag) -> None:
        self.errors |= flag
        if self.state != FirmwareState.ESTOP:
            self.state = FirmwareState.FAULT

    def command(self, now_ns: int, velocity_mms: float, dt_s: float) -> LegCommand:
        """The motor's action for this step; also runs the boot timer, watchdog and jam detection."""
        if self.state == FirmwareState.BOOT and now_ns - self.boot_ns >= self.cfg.sim.boot_time_s * NS_PER_S:
            self.state = FirmwareState.IDLE
        params = self.params
        if self.state == FirmwareState.ENABLED and now_ns - self.last_target_ns > params[_WATCHDOG_MS] * 1e6:
            self.state = FirmwareState.HOLDING
            self.errors |= ErrorFlag.WATCHDOG
            self.target_mm = self.reading_mm
        jammed = self.faults.jammed
        brake = self.state not in _DRIVING or (self.state == FirmwareState.HOLDING and self._brake_on_watchdog)
        if brake:
            self.force_cmd_n = 0.0
            self.saturated_since_ns = None
            return self._set_command(0.0, 0.0, True)
        kp, ki, kd = params[_KP], params[_KI], params[_KD]
        limit = params[_FORCE_LIMIT_N]
        if self.faults.stall_limit_n is not None:
            limit = min(limit, self.faults.stall_limit_n)
        error_m = (self.target_mm - self.reading_mm) * 1e-3
        v_ms = velocity_mms * 1e-3
        unsat = kp * error_m + ki * (self.integral + error_m * dt_s) - kd * v_ms
        if abs(unsat) < limit:
            self.integral += error_m * dt_s  # anti-windup: integrate only while not saturated
            explicit = kp * error_m + ki * self.integral
            self.force_cmd_n = explicit - kd * v_ms
            self.saturated_since_ns = None
            return self._set_command(explicit, kd, jammed)
        self.force_cmd_n = math.copysign(limit, unsat)
        if not int(self.errors) & _FORCE_LIMIT:
            self.errors |= ErrorFlag.FORCE_LIMIT
        if self.saturated_since_ns is None:
            self.saturated_since_ns = now_ns
        elif abs(velocity_mms) < 0.1 and now_ns - self.saturated_since_ns > _JAM_DETECT_S * NS_PER_S:
            self._fault(ErrorFlag.JAM)
        return self._set_command(self.force_cmd_n, 0.0, jammed)

    def _set_command(self, force_n: float, damping_ns_m: float, locked: bool) -> LegCommand:
        """This step's command, in the one LegCommand the firmware owns (the plant reads it at once)."""
        c = self._command
        c.force_n, c.damping_ns_m, c.locked = force_n, damping_ns_m, locked
        return c

    def outgoing(self, now_ns: int, velocity_mms: float, force_n: float, at_limit: bool) -> list[Message]:
        """Frames to send now: parameter answers, feedback (after a target and at the feedback rate), heartbeat."""
        if at_limit and self.state in _DRIVING and not int(self.errors) & _END_STOP:
            self.errors |= ErrorFlag.END_STOP
        out, self.pending = self.pending, []
        if self.state != FirmwareState.BOOT and (self.feedback_due or now_ns >= self.next_feedback_ns):
            self.feedback_due = False
            self.next_feedback_ns = now_ns + int(NS_PER_S / self.params[_FEEDBACK_HZ])
            errors = int(self.errors)
            flags = _ERROR if errors else 0
            if self.state == FirmwareState.HOLDING:
                flags |= _WATCHDOG
            if at_limit or (errors & _FORCE_LIMIT and self.saturated_since_ns is not None):
                flags |= _AT_LIMIT
            if errors & _SENSOR_FAULT:
                flags |= _SENSOR
            length = min(max(self.reading_mm, 0.0), 1048.575)
            force_n += self.force_bias_n
            if self.force_noise_n:
                if not self._force_noise:
                    self._force_noise = self.rng.normal(0.0, self.force_noise_n, 4096).tolist()
                force_n += self._force_noise.pop()
            fb = Feedback(
                self.node,
                length,
                max(-327.68, min(327.67, velocity_mms)),
                max(-3276.8, min(3276.7, force_n)),
                self.state,
                _FEEDBACK_FLAGS[flags],
                self.counter,
            )
            if self.faults.feedback_delay_ms > 0:
                self.delayed.append((now_ns + int(self.faults.feedback_delay_ms * 1e6), fb))
            else:
                out.append(fb)
        while self.delayed and self.delayed[0][0] <= now_ns:
            out.append(self.delayed.popleft()[1])
        if now_ns >= self.next_heartbeat_ns:
            self.next_heartbeat_ns = now_ns + int(NS_PER_S / self.cfg.sim.heartbeat_rate_hz)
            out.append(Heartbeat(self.node, self.state, self.errors, self.rejected, (now_ns - self.boot_ns) // 1_000_000))
        if self.faults.silent:
            return []
        return out

    @property
    def fault_class_active(self) -> bool:
        return bool(self.errors & FAULT_CLASS)
