"""CANopen (CiA 301) and the CiA 402 drive profile, pure: COB-IDs, NMT, SYNC, the PDOs the driver maps, the power
state machine, EMCY with its error code and register named. No I/O; frames are (arbitration id, bytes).

The PDO layout is the one the boot (``tvc.io.cia402_boot``) writes to every drive:
RPDO1 (0x200 + node): controlword 0x6040 (u16), target position 0x607A (i32), 6 bytes, taken at the next SYNC;
TPDO1 (0x180 + node): statusword 0x6041 (u16), position actual 0x6064 (i32), torque actual 0x6077 (i16, per
mille of the rated force), 8 bytes, sent after every SYNC (transmission type 1). With no force mapped
(``rated_force_n`` 0) TPDO1 is 6 bytes.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_TX_BASE = 0x580  # server → client
SDO_RX_BASE = 0x600  # client → server
HEARTBEAT_BASE = 0x700

OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_MODES = 0x6060
OD_MODES_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_FOLLOWING_WINDOW = 0x6065
OD_FOLLOWING_TIMEOUT = 0x6066
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_TARGET_POSITION = 0x607A
OD_SOFTWARE_LIMIT = 0x607D
OD_QUICK_STOP_OPTION = 0x605A
OD_PROFILE_VELOCITY = 0x6081
OD_SUPPORTED_MODES = 0x6502
OD_ERROR_CODE = 0x603F

RPDO1_MAP = ((OD_CONTROLWORD, 0, 16), (OD_TARGET_POSITION, 0, 32))
TPDO1_MAP = ((OD_STATUSWORD, 0, 16), (OD_POSITION_ACTUAL, 0, 32), (OD_TORQUE_ACTUAL, 0, 16))
TPDO1_MAP_NO_FORCE = TPDO1_MAP[:2]

_CW_POS = struct.Struct("<Hi")
_SW_POS = struct.Struct("<Hi")
_SW_POS_TQ = struct.Struct("<Hih")
_EMCY = struct.Struct("<HB5s")


class Nmt(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """The state byte of a heartbeat (0x00: the boot-up message)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class Mode(enum.IntEnum):
    PROFILE_POSITION = 1
    CYCLIC_SYNC_POSITION = 8


class Cw(enum.IntEnum):
    """Controlword commands (bits 0-3, 7)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  # also "disable operation" from operation enabled
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


CW_NEW_SET_POINT = 1 << 4  # PP: a new target
CW_CHANGE_IMMEDIATELY = 1 << 5  # PP: the new target replaces the one in progress


class State(enum.Enum):
    NOT_READY = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION = "fault_reaction_active"
    FAULT = "fault"


# (mask, value, state), the CiA 402 table: the 0x4F states first
_STATES = (
    (0x4F, 0x00, State.NOT_READY),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION),
    (0x4F, 0x08, State.FAULT),
)
STATUSWORD_OF = {
    State.NOT_READY: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION: 0x0F,
    State.FAULT: 0x08,
}


class Sw(enum.IntFlag):
    """Statusword bits beyond the state."""

    VOLTAGE_ENABLED = 1 << 4
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT = 1 << 11
    SET_POINT_ACK = 1 << 12  # PP; in CSP: target position ignored (0: ignored)
    FOLLOWING_ERROR = 1 << 13


def state_of(statusword: int) -> State | None:
    """The power state a statusword shows (None: a combination the profile does not define)."""
    for mask, value, state in _STATES:
        if statusword & mask == value:
            return state
    return None


def next_controlword(state: State | None, goal: str) -> int:
    """The controlword that moves a drive one step toward ``goal``: "enabled" (shutdown, switch on, enable
    operation), "disabled" (disable voltage) or "quick_stop". From quick stop active and from a fault the way to
    enabled starts with disable voltage; a fault itself is left only by ``Cw.FAULT_RESET``, sent on its own."""
    if goal == "quick_stop":
        return Cw.QUICK_STOP
    if goal != "enabled":
        return Cw.DISABLE_VOLTAGE
    return Cw.DISABLE_VOLTAGE if state is None else _TOWARD_ENABLED.get(state, Cw.DISABLE_VOLTAGE)


_TOWARD_ENABLED = {
    State.SWITCH_ON_DISABLED: Cw.SHUTDOWN,
    State.READY: Cw.SWITCH_ON,
    State.SWITCHED_ON: Cw.ENABLE_OPERATION,
    State.OPERATION_ENABLED: Cw.ENABLE_OPERATION,
}


def nmt(command: Nmt, node: int = 0) -> tuple[int, bytes]:
    return NMT_ID, bytes((int(command), node))


def sync() -> tuple[int, bytes]:
    return SYNC_ID, b""


def rpdo1(node: int, controlword: int, target: int) -> tuple[int, bytes]:
    return RPDO1_BASE + node, _CW_POS.pack(controlword & 0xFFFF, target)


def decode_rpdo1(data: bytes) -> tuple[int, int]:
    """(controlword, target) of an RPDO1; ``struct.error`` when it is not 6 bytes."""
    controlword, target = _CW_POS.unpack(data)
    return controlword, target


@dataclass(frozen=True, slots=True)
class Tpdo1:
    statusword: int
    position: int
    torque_per_mille: int | None  # None: not mapped


def tpdo1(statusword: int, position: int, torque: int | None) -> bytes:
    if torque is None:
        return _SW_POS.pack(statusword, position)
    return _SW_POS_TQ.pack(statusword, position, max(-32768, min(32767, torque)))


def decode_tpdo1(data: bytes) -> Tpdo1:
    """A TPDO1 of 6 (no force) or 8 bytes; ``ValueError`` otherwise."""
    if len(data) == 8:
        sw, pos, tq = _SW_POS_TQ.unpack(data)
        return Tpdo1(sw, pos, tq)
    if len(data) == 6:
        sw, pos = _SW_POS.unpack(data)
        return Tpdo1(sw, pos, None)
    raise ValueError(f"TPDO1 of {len(data)} bytes, expected 6 or 8")


# ---------------------------------------------------------------- EMCY
_EMCY_CODES = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit at outputs",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x5080: "device hardware",
    0x6010: "software reset (watchdog)",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "device specific",
}
_EMCY_FAMILIES = {
    0x1: "generic",
    0x2: "current",
    0x3: "voltage",
    0x4: "temperature",
    0x5: "device hardware",
    0x6: "device software",
    0x7: "additional modules",
    0x8: "monitoring",
    0x9: "external error",
    0xF: "additional functions",
}
_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication", "device profile", "reserved", "manufacturer")


def emcy_name(code: int) -> str:
    """The error code's name: its own where the profile names it, its family otherwise."""
    if code in _EMCY_CODES:
        return _EMCY_CODES[code]
    if code >> 8 == 0xFF:
        return "device specific"
    family = _EMCY_FAMILIES.get(code >> 12, "unknown")
    return f"{family} (0x{code:04X})"


def register_names(register: int) -> tuple[str, ...]:
    return tuple(name for bit, name in enumerate(_REGISTER_BITS) if register & (1 << bit))


@dataclass(frozen=True, slots=True)
class Emcy:
    node: int
    code: int
    register: int
    manufacturer: bytes

    @property
    def name(self) -> str:
        return emcy_name(self.code)

    @property
    def text(self) -> str:
        regs = ", ".join(register_names(self.register)) or "none"
        return f"EMCY 0x{self.code:04X} {self.name}, error register 0x{self.register:02X} ({regs})"


def emcy(node: int, code: int, register: int, manufacturer: bytes = b"\0" * 5) -> tuple[int, bytes]:
    return EMCY_BASE + node, _EMCY.pack(code, register, manufacturer[:5].ljust(5, b"\0"))


def decode_emcy(node: int, data: bytes) -> Emcy:
    """``ValueError`` unless 8 bytes."""
    if len(data) != 8:
        raise ValueError(f"EMCY of {len(data)} bytes, expected 8")
    code, register, manufacturer = _EMCY.unpack(data)
    return Emcy(node, code, register, manufacturer)


def heartbeat(node: int, state: NmtState) -> tuple[int, bytes]:
    return HEARTBEAT_BASE + node, bytes((int(state),))


# ---------------------------------------------------------------- units
@dataclass(frozen=True, slots=True)
class Scale:
    """One leg's position scale: ``length_mm = offset_mm + direction * position / increments_per_mm``."""

    increments_per_mm: float
    offset_mm: float
    direction: int
    rated_force_n: float  # 0: no force mapped

    def position(self, length_mm: float) -> int:
        return round(self.direction * (length_mm - self.offset_mm) * self.increments_per_mm)

    def length_mm(self, position: int) -> float:
        return self.offset_mm + self.direction * position / self.increments_per_mm

    def force_n(self, torque_per_mille: int) -> float:
        return self.direction * torque_per_mille * self.rated_force_n / 1000.0

    def torque(self, force_n: float) -> int:
        return round(self.direction * force_n * 1000.0 / self.rated_force_n) if self.rated_force_n else 0

    def limits(self, lo_mm: float, hi_mm: float) -> tuple[int, int]:
        """0x607D sub 1 and 2 (min, max) for the lengths ``lo_mm``..``hi_mm``."""
        a, b = self.position(lo_mm), self.position(hi_mm)
        return min(a, b), max(a, b)


def map_entry(index: int, sub: int, bits: int) -> int:
    """A PDO mapping entry (0x1600/0x1A00 sub 1..8)."""
    return index << 16 | sub << 8 | bits
