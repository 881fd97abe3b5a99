"""The actuator CAN protocol, pure: typed messages ↔ (arbitration id, bytes), through ``config/actuators.dbc``.

The DBC is the single definition of the wire format; this module only maps its messages to typed
Python values and back, and rejects what does not fit (unknown id, wrong length, a value outside its
signal's range) with a CodecError whose ``reason`` is a short counter key. The bits are packed by
``_Layout``, built once per message from cantools' signal definitions (start bit, length, sign, scale,
offset, float) and checked against cantools' own encoder and decoder in the tests: every signal of the
protocol is little-endian, so a frame is one integer, and this is several times cheaper per frame
than cantools' general path (the simulator sends some 600 frames a second). Identifiers follow ODrive's CAN Simple: an 11-bit
id is
``node_id << 5 | command``; node 0 addresses all three actuators at once. Every node uses the same
layout, so the codec serves any node id from 1 to 63 from the DBC's node-1 templates.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools
import cantools.database.conversion

from tvc.config import data_path
from tvc.errors import ConfigError, TvcError
from tvc.frozen import quick_init

GROUP_NODE = 0
PROTOCOL_VERSION = 1
MAX_NODE = 63


class Command(enum.IntEnum):
    HEARTBEAT = 0x01
    CONTROL = 0x02
    TARGET = 0x03
    FEEDBACK = 0x04
    PARAM_READ = 0x05
    PARAM_WRITE = 0x06
    PARAM_ANSWER = 0x07
    SIM_LOAD = 0x1E  # group only (node 0): the simulated plant's loads
    SIM_FAULT = 0x1F


class FirmwareState(enum.IntEnum):
    BOOT = 0
    IDLE = 1
    ENABLED = 2
    HOLDING = 3
    FAULT = 4
    ESTOP = 5


class Action(enum.IntEnum):
    ENABLE = 1
    DISABLE = 2
    CLEAR_FAULT = 3
    ESTOP = 4
    HOME = 5
    SET_WATCHDOG = 6
    REBOOT = 7


class ParamId(enum.IntEnum):
    KP = 1
    KI = 2
    KD = 3
    FORCE_LIMIT_N = 4
    STROKE_MIN_MM = 5
    STROKE_MAX_MM = 6
    FEEDBACK_RATE_HZ = 7
    WATCHDOG_TIMEOUT_MS = 8
    HOME_LENGTH_MM = 9
    MAX_VELOCITY_MM_S = 10
    PROTOCOL_VERSION = 11
    FIRMWARE_VERSION = 12


class ParamStatus(enum.IntEnum):
    OK = 0
    UNKNOWN_PARAM = 1
    OUT_OF_RANGE = 2
    READ_ONLY = 3
    NOT_ALLOWED_IN_STATE = 4


class FaultMode(enum.IntEnum):
    NONE = 0
    SILENT = 1
    SENSOR_STUCK = 2
    SENSOR_DRIFT = 3
    SENSOR_SPIKE = 4
    JAM = 5
    STALL = 6
    CORRUPT_FRAMES = 7
    DELAY_FEEDBACK = 8
    REBOOT = 9
    COULOMB_FRICTION = 10  # added friction on this leg (N), opposing its motion; 0 removes it
    VISCOUS_FRICTION = 11  # added viscous friction on this leg (N·s/m); 0 removes it


class SimLoadQuantity(enum.IntEnum):
    """What a SimLoad frame sets on the simulated plant (N)."""

    THRUST = 1
    LATERAL_I = 2
    LATERAL_J = 3


class ErrorFlag(enum.IntFlag):
    """Heartbeat ErrorFlags: latched until CLEAR_FAULT."""

    WATCHDOG = 1 << 0
    TARGET_OUT_OF_STROKE = 1 << 1
    BAD_FRAME = 1 << 2
    UNKNOWN_COMMAND = 1 << 3
    NOT_ENABLED = 1 << 4
    FORCE_LIMIT = 1 << 5
    END_STOP = 1 << 6
    SENSOR_FAULT = 1 << 7
    JAM = 1 << 8
    ESTOP = 1 << 9
    PARAM_REJECTED = 1 << 10
    REBOOTED = 1 << 11


FAULT_CLASS = ErrorFlag.SENSOR_FAULT | ErrorFlag.JAM
"""Errors that put the firmware into FAULT; the others are only reported."""


class FeedbackFlag(enum.IntFlag):
    ERROR = 1 << 0
    WATCHDOG = 1 << 1
    AT_LIMIT = 1 << 2
    SENSOR = 1 << 3


class CodecError(TvcError):
    """A frame that does not fit the protocol. ``reason``: unknown_id, bad_length, extended_id, bad_value."""

    def __init__(self, reason: str, arbitration_id: int, detail: str) -> None:
        self.reason = reason
        self.arbitration_id = arbitration_id
        super().__init__(f"frame 0x{arbitration_id:03X}: {detail}")


def frame_id(node: int, command: int) -> int:
    return (node << 5) | command


def split_id(arbitration_id: int) -> tuple[int, int]:
    return arbitration_id >> 5, arbitration_id & 0x1F


@quick_init
@dataclass(frozen=True)
class Heartbeat:
    node: int
    state: FirmwareState
    error_flags: ErrorFlag
    rejected_frames: int
    uptime_ms: int
    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True)
class Control:
    node: int  # GROUP_NODE for all
    action: Action
    argument: int = 0


@dataclass(frozen=True)
class Target:
    node: int
    length_mm: float
    counter: int


@quick_init
@dataclass(frozen=True)
class GroupTarget:
    lengths_mm: tuple[float, float, float]
    counter: int


@quick_init
@dataclass(frozen=True)
class Feedback:
    node: int
    length_mm: float
    velocity_mms: float
    force_n: float
    state: FirmwareState
    flags: FeedbackFlag
    counter: int


@dataclass(frozen=True)
class ParamRead:
    node: int
    param: int


@dataclass(frozen=True)
class ParamWrite:
    node: int
    param: int
    value: float


@dataclass(frozen=True)
class ParamAnswer:
    node: int
    param: int
    status: ParamStatus
    value: float


@dataclass(frozen=True)
class SimFault:
    node: int
    mode: FaultMode
    value: float = 0.0


@dataclass(frozen=True)
class SimLoad:
    """Simulator only, to all nodes: a load on the plant (a finite value; the codec refuses NaN and infinities)."""

    quantity: SimLoadQuantity
    value_n: float


Message = Heartbeat | Control | Target | GroupTarget | Feedback | ParamRead | ParamWrite | ParamAnswer | SimFault | SimLoad

_PER_NODE = {
    Command.HEARTBEAT: "Heartbeat",
    Command.CONTROL: "Control",
    Command.TARGET: "Target",
    Command.FEEDBACK: "Feedback",
    Command.PARAM_READ: "ParamRead",
    Command.PARAM_WRITE: "ParamWrite",
    Command.PARAM_ANSWER: "ParamAnswer",
    Command.SIM_FAULT: "SimFault",
}
_GROUP = {Command.CONTROL: "GroupControl", Command.TARGET: "GroupTarget", Command.SIM_LOAD: "SimLoad"}


class Codec:
    def __init__(self, db: cantools.database.can.Database) -> None:
        self.db = db
        self._node_templates = {cmd: db.get_message_by_name(f"{name}_1") for cmd, name in _PER_NODE.items()}
        self._group_templates = {cmd: db.get_message_by_name(name) for cmd, name in _GROUP.items()}
        self._layouts = {m.name: _Layout(m) for m in (*self._node_templates.values(), *self._group_templates.values())}

    @classmethod
    def from_file(cls, path: str | Path | None = None) -> Codec:
        db = cantools.database.load_file(str(path or default_dbc_path()), strict=True)
        if not isinstance(db, cantools.database.can.Database):
            raise ConfigError("can.dbc", f"{path or default_dbc_path()} is not a CAN database")
        return cls(db)

    def _template(self, node: int, cmd: int, arbitration_id: int) -> cantools.database.can.Message:
        msg: cantools.database.can.Message | None = None
        if node == GROUP_NODE:
            msg = self._group_templates.get(cmd)  # type: ignore[call-overload]
        elif node <= MAX_NODE:
            msg = self._node_templates.get(cmd)  # type: ignore[call-overload]
        if msg is None:
            raise CodecError("unknown_id", arbitration_id, f"node {node} command 0x{cmd:02X} is not in the protocol")
        return msg

    # ------------------------------------------------------------------ decode
    def decode(self, arbitration_id: int, data: bytes, is_extended_id: bool = False) -> Message:
        if is_extended_id:
            raise CodecError("extended_id", arbitration_id, "29-bit ids are not part of the protocol")
        node, cmd = split_id(arbitration_id)
        msg = self._template(node, cmd, arbitration_id)
        if len(data) != msg.length:
            raise CodecError(
                "bad_length", arbitration_id, f"{msg.name.rsplit('_', 1)[0]} needs {msg.length} bytes, got {len(data)}"
            )
        s = self._layouts[msg.name].unpack(data)
        try:
            return self._typed(node, cmd, s)
        except ValueError as exc:
            raise CodecError("bad_value", arbitration_id, str(exc)) from exc

    def _typed(self, node: int, cmd: int, s: dict[str, float]) -> Message:
        if node == GROUP_NODE:
            if cmd == Command.TARGET:
                return GroupTarget((s["TargetLength1"], s["TargetLength2"], s["TargetLength3"]), int(s["Counter"]))
            if cmd == Command.SIM_LOAD:
                if not math.isfinite(s["Value"]):
                    raise ValueError(f"SimLoad value {s['Value']} is not finite")
                return SimLoad(SimLoadQuantity(int(s["Quantity"])), s["Value"])
            return Control(GROUP_NODE, Action(int(s["Action"])), int(s["Argument"]))
        if cmd == Command.FEEDBACK:
            state, flags = int(s["State"]), int(s["Flags"])
            return Feedback(
                node,
                s["Length"],
                s["Velocity"],
                s["Force"],
                _STATES[state] if state in _STATES else FirmwareState(state),
                _FEEDBACK_FLAGS[flags] if flags in _FEEDBACK_FLAGS else FeedbackFlag(flags),
                int(s["Counter"]),
            )
        if cmd == Command.HEARTBEAT:
            state = int(s["State"])
            return Heartbeat(
                node,
                _STATES[state] if state in _STATES else FirmwareState(state),
                ErrorFlag(int(s["ErrorFlags"])),
                int(s["RejectedFrames"]),
                int(s["Uptime"]),
                int(s["ProtocolVersion"]),
            )
        if cmd == Command.TARGET:
            return Target(node, s["TargetLength"], int(s["Counter"]))
        if cmd == Command.CONTROL:
            return Control(node, Action(int(s["Action"])), int(s["Argument"]))
        if cmd == Command.PARAM_READ:
            return ParamRead(node, int(s["ParamId"]))
        if cmd == Command.PARAM_WRITE:
            return ParamWrite(node, int(s["ParamId"]), float(s["Value"]))
        if cmd == Command.PARAM_ANSWER:
            return ParamAnswer(node, int(s["ParamId"]), ParamStatus(int(s["Status"])), float(s["Value"]))
        return SimFault(node, FaultMode(int(s["Mode"])), float(s["Value"]))

    # ------------------------------------------------------------------ encode
    def encode(self, m: Message) -> tuple[int, bytes]:
        """(arbitration id, data) for a message. Values outside a signal's range raise CodecError."""
        if isinstance(m, GroupTarget):
            node, cmd = GROUP_NODE, Command.TARGET
            values = {
                "TargetLength1": m.lengths_mm[0],
                "TargetLength2": m.lengths_mm[1],
                "TargetLength3": m.lengths_mm[2],
                "Counter": m.counter & 0xF,
            }
        elif isinstance(m, Control):
            node, cmd = m.node, Command.CONTROL
            values = {"Action": int(m.action), "Argument": m.argument}
        elif isinstance(m, Target):
            node, cmd = m.node, Command.TARGET
            values = {"TargetLength": m.length_mm, "Counter": m.counter & 0xF}
        elif isinstance(m, Feedback):
            node, cmd = m.node, Command.FEEDBACK
            values = {
                "Length": m.length_mm,
                "Velocity": m.velocity_mms,
                "Force": m.force_n,
                "State": int(m.state),
                "Flags": int(m.flags),
                "Counter": m.counter & 0xF,
            }
        elif isinstance(m, Heartbeat):
            node, cmd = m.node, Command.HEARTBEAT
            values = {
                "State": int(m.state),
                "ProtocolVersion": m.protocol_version,
                "ErrorFlags": int(m.error_flags),
                "RejectedFrames": m.rejected_frames & 0xFF,
                "Uptime": m.uptime_ms & 0xFFFFFFFF,
            }
        elif isinstance(m, ParamRead):
            node, cmd = m.node, Command.PARAM_READ
            values = {"ParamId": m.param}
        elif isinstance(m, ParamWrite):
            node, cmd = m.node, Command.PARAM_WRITE
            values = {"ParamId": m.param, "Value": m.value}
        elif isinstance(m, ParamAnswer):
            node, cmd = m.node, Command.PARAM_ANSWER
            values = {"ParamId": m.param, "Status": int(m.status), "Value": m.value}
        elif isinstance(m, SimLoad):
            if not math.isfinite(m.value_n):
                raise CodecError("bad_value", frame_id(GROUP_NODE, Command.SIM_LOAD), f"SimLoad value {m.value_n} is not finite")
            node, cmd = GROUP_NODE, Command.SIM_LOAD
            values = {"Quantity": int(m.quantity), "Value": m.value_n}
        else:
            node, cmd = m.node, Command.SIM_FAULT
            values = {"Mode": int(m.mode), "Value": m.value}
        arbitration_id = frame_id(node, cmd)
        msg = self._template(node, cmd, arbitration_id)
        try:
            data = self._layouts[msg.name].pack(values)
        except (ValueError, KeyError, OverflowError, struct.error) as exc:
            raise CodecError("bad_value", arbitration_id, f"cannot encode {type(m).__name__}: {exc}") from exc
        return arbitration_id, bytes(data)


# the members by value, looked up per received frame (an enum's call costs about 1 µs; these, a dict's lookup)
_STATES = {m.value: m for m in FirmwareState}
_FEEDBACK_FLAGS = {v: FeedbackFlag(v) for v in range(1 << len(FeedbackFlag))}
_F32 = struct.Struct("<I")  # a float32 signal's bits as an integer


class _Layout:
    """One message's little-endian bit layout: values ↔ bytes as cantools would encode and decode them."""

    def __init__(self, msg: cantools.database.can.Message) -> None:
        if any(sig.byte_order != "little_endian" or (sig.is_float and sig.length != 32) for sig in msg.signals):
            raise ValueError(f"{msg.name}: only little-endian integer and float32 signals are supported")
        self.length = msg.length
        self.signals = tuple(
            (
                sig.name,
                sig.start,
                sig.length,
                (1 << sig.length) - 1,
                sig.is_signed,
                sig.is_float,
                sig.conversion,
                *_signal_range(sig),
            )
            for sig in msg.signals
        )
        # decoding's conversions, resolved once: (name, start, length, mask, signed, float32, scale, offset, conv);
        # scale None: the identity; conv not None: a conversion other than these, called
        self.decoders = tuple(
            (name, start, length, mask, signed, is_float, *_linear(conv))
            for name, start, length, mask, signed, is_float, conv, _, _ in self.signals
        )
        # encoding's, resolved once: (name, start, mask, float32, scale, offset, conv, lo, hi); scale None: the
        # identity; conv not None: a conversion other than these (cantools' exact integer one among them), called
        self.encoders = tuple(
            (name, start, mask, is_float, *_linear(conv, encoding=True), lo, hi)
            for name, start, _, mask, _, is_float, conv, lo, hi in self.signals
        )

    def pack(self, values: dict[str, float]) -> bytes:
        """Raise ValueError for a value outside its signal's range (or NaN): cantools' strict check."""
        word = 0
        for name, start, mask, is_float, scale, offset, conv, lo, hi in self.encoders:
            v = values[name]
            if not lo <= v <= hi:
                raise ValueError(f"signal {name} value {v} outside [{lo:g}, {hi:g}]")
            if conv is not None:
                raw = conv.numeric_scaled_to_raw(v)
            elif scale is None:
                raw = v if is_float else round(v)  # cantools' identity
            else:
                raw = (v - offset) / scale  # cantools' linear conversion
                if not is_float:
                    raw = round(raw)
            if is_float:
                raw = _F32.unpack(struct.pack("<f", raw))[0]
            word |= (int(raw) & mask) << start
        return word.to_bytes(self.length, "little")

    def unpack(self, data: bytes) -> dict[str, float]:
        word = int.from_bytes(data, "little")
        out: dict[str, float] = {}
        for name, start, length, mask, signed, is_float, scale, offset, conv in self.decoders:
            raw = (word >> start) & mask
            if is_float:
                raw = struct.unpack("<f", _F32.pack(raw))[0]
            elif signed and raw >> (length - 1):
                raw -= 1 << length
            if conv is not None:
                out[name] = float(conv.raw_to_scaled(raw, decode_choices=False))
            elif scale is None:
                out[name] = float(raw)
            else:
                out[name] = float(raw * scale + offset)  # as cantools' linear conversions compute it
        return out


def _linear(conv: Any, encoding: bool = False) -> tuple[Any, Any, Any]:
    """(scale, offset, None) of a linear conversion, (None, None, None) of the identity, (None, None, conv) of any
    other: what decoding without choices does (a signal with choices converts as its underlying conversion). For
    ``encoding``, cantools' integer conversion is among the others: it keeps a whole quotient exact."""
    if isinstance(conv, cantools.database.conversion.NamedSignalConversion):
        conv = getattr(conv, "_conversion", conv)
    integer = cantools.database.conversion.LinearIntegerConversion
    if type(conv) is cantools.database.conversion.LinearConversion or (type(conv) is integer and not encoding):
        return conv.scale, conv.offset, None
    if type(conv) is cantools.database.conversion.IdentityConversion:
        return None, None, None
    return None, None, conv


def _signal_range(sig: cantools.database.can.Signal) -> tuple[float, float]:
    """The physical range a signal accepts: its DBC minimum/maximum (with cantools' rounding slack), or,
    where the DBC gives none, what its raw bits can hold."""
    scale, offset = sig.conversion.scale, sig.conversion.offset
    raw = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
    ends = sorted((raw[0] * scale + offset, raw[1] * scale + offset))
    slack = abs(scale) * 1e-6
    lo = sig.minimum - slack if sig.minimum is not None else ends[0]
    hi = sig.maximum + slack if sig.maximum is not None else ends[1]
    return lo, hi


def default_dbc_path() -> Path:
    return data_path("actuators.dbc")
