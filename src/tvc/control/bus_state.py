"""What the driver knows of the bus, pure: the newest feedback and heartbeat per actuator, and counters.

``ingest`` takes a received frame (id, data, flags, arrival time); everything that does not fit the
protocol is rejected and counted by reason, never raised. ``frames_for`` turns a tick's output into
frames to send. The CAN adapter and the virtual-time test rig share this.
"""

from __future__ import annotations

from collections import Counter

from tvc.config import Config
from tvc.control.feedforward import ActuatorGains
from tvc.control.status import Fault, GainsSource
from tvc.control.supervisor import LegFeedback, LegHeartbeat, Legs
from tvc.control.tick import GAIN_PARAMS, TickOutput
from tvc.protocol.codec import (
    GROUP_NODE,
    Action,
    Codec,
    CodecError,
    Control,
    Feedback,
    GroupTarget,
    Heartbeat,
    ParamAnswer,
    ParamRead,
    ParamStatus,
    split_id,
)


class BusState:
    def __init__(self, codec: Codec, cfg: Config) -> None:
        """An answered gain far from the configured ones is rejected (``implausible_gain``,
        ``ActuatorGains.plausible``): the leg keeps the gains it had."""
        self.codec = codec
        self.watchdog_ms = cfg.control.actuator_watchdog_ms
        self.configured = ActuatorGains.configured(cfg.actuator)
        self.node_ids = node_ids = cfg.can.node_ids
        self.leg_of = {n: i for i, n in enumerate(node_ids)}
        self.feedback: list[LegFeedback | None] = [None, None, None]
        self.heartbeat: list[LegHeartbeat | None] = [None, None, None]
        self.param_answers: list[ParamAnswer] = []
        self._gain_values: list[dict[int, float]] = [{}, {}, {}]  # KP, KI, KD as answered (read or written)
        self._gains: Legs[ActuatorGains] = (None, None, None)  # ``gains``, made again only when an answer came
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.error_frames = 0
        self.counter = 0

    def ingest(
        self,
        arbitration_id: int,
        data: bytes,
        stamp_ns: int,
        is_extended_id: bool = False,
        is_error_frame: bool = False,
        is_remote_frame: bool = False,
        frame_time_s: float | None = None,
    ) -> None:
        """``stamp_ns``: monotonic arrival time (staleness); ``frame_time_s``: the bus's own receive time
        (SocketCAN's kernel timestamp), which stays right when the process reads late frames in a bunch."""
        self.received += 1
        if is_error_frame:
            self.error_frames += 1
            return
        if is_remote_frame:
            self.rejected["remote_frame"] += 1
            return
        node, _ = split_id(arbitration_id)
        if is_extended_id or node not in self.leg_of:
            self.rejected["foreign"] += 1 if node != GROUP_NODE or is_extended_id else 0
            return
        try:
            msg = self.codec.decode(arbitration_id, data)
        except CodecError as exc:
            self.rejected[exc.reason] += 1
            return
        leg = self.leg_of[node]
        if isinstance(msg, Feedback):  # the fields by position: no dict of them made and unpacked per frame
            self.feedback[leg] = LegFeedback(
                msg.node,
                msg.length_mm,
                msg.velocity_mms,
                msg.force_n,
                msg.state,
                msg.flags,
                msg.counter,
                stamp_ns=stamp_ns,
                frame_ns=int(frame_time_s * 1e9) if frame_time_s else stamp_ns,
            )
        elif isinstance(msg, Heartbeat):
            self.heartbeat[leg] = LegHeartbeat(
                msg.node, msg.state, msg.error_flags, msg.rejected_frames, msg.uptime_ms, msg.protocol_version, stamp_ns=stamp_ns
            )
        elif isinstance(msg, ParamAnswer):
            self.param_answers.append(msg)
            del self.param_answers[:-32]
            if msg.status == ParamStatus.OK and msg.param in GAIN_PARAMS:
                if self.configured.plausible(GAIN_PARAMS.index(msg.param), msg.value):
                    self._gain_values[leg][msg.param] = msg.value
                    self._gains = self._gains_of()
                else:
                    self.rejected["implausible_gain"] += 1
        else:
            self.rejected["unexpected_command"] += 1  # another driver on the bus, or an echo

    def snapshot(self) -> tuple[Legs[LegFeedback], Legs[LegHeartbeat]]:
        (f1, f2, f3), (h1, h2, h3) = self.feedback, self.heartbeat
        return (f1, f2, f3), (h1, h2, h3)

    def gains(self) -> Legs[ActuatorGains]:
        """Each actuator's loop gains once it has answered all three (ParamRead at start, or a ParamWrite); the
        records are made when an answer comes, not every tick."""
        return self._gains

    def _gains_of(self) -> Legs[ActuatorGains]:
        def of(values: dict[int, float]) -> ActuatorGains | None:
            if len(values) < len(GAIN_PARAMS):
                return None
            kp, ki, kd = (values[p] for p in GAIN_PARAMS)
            return ActuatorGains(kp, ki, kd, GainsSource.READ)

        g1, g2, g3 = (of(v) for v in self._gain_values)
        return g1, g2, g3

    def findings(self) -> tuple[Fault, ...]:
        """Faults the protocol alone shows: none in this one (``Cia402Bus`` has some)."""
        return ()

    def take_notes(self) -> tuple[()]:
        return ()

    def frames_for(self, out: TickOutput, now_ns: int = 0) -> list[tuple[int, bytes]]:
        """The tick's frames. Each ENABLE comes after a SET_WATCHDOG of ``control.actuator_watchdog_ms``: an
        actuator that misses a few ticks' targets then holds its length, and the next target resumes it."""
        frames = []
        for node, action in out.controls:
            if action == Action.ENABLE and self.watchdog_ms:
                frames.append(self.codec.encode(Control(node, Action.SET_WATCHDOG, self.watchdog_ms)))
            frames.append(self.codec.encode(Control(node, action)))
        frames += [self.codec.encode(ParamRead(node, param)) for node, param in out.param_reads]
        if out.group_target_mm is not None:
            frames.append(self.codec.encode(GroupTarget(out.group_target_mm, self.counter)))
            self.counter = (self.counter + 1) & 0xF
        return frames
