"""A small CANopen decoder for `candump -L` logs, independent of python canopen and of tvc's own protocol module:
CiA 301's predefined connection set and expedited SDO, CiA 402's statusword table, from the specifications'
numbers written out here again (so that a mistake in ``tvc.protocol.cia402`` cannot hide itself)."""

from __future__ import annotations

import struct
from dataclasses import dataclass


@dataclass(frozen=True)
class Frame:
    t_s: float
    can_id: int
    data: bytes


@dataclass(frozen=True)
class SdoWrite:
    t_s: float
    node: int
    index: int
    sub: int
    value: int  # unsigned, as sent


def read_log(text: str) -> list[Frame]:
    """Every complete line of a `candump -L` log: ``(1700000000.123456) vcan0 123#11223344``."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 3 or "#" not in parts[2] or not parts[0].startswith("("):
            continue
        can_id, _, data = parts[2].partition("#")
        try:
            out.append(Frame(float(parts[0].strip("()")), int(can_id, 16), bytes.fromhex(data)))
        except ValueError:
            continue  # the line candump was still writing
    return out


def nmt(frames: list[Frame]) -> list[tuple[float, int, int]]:
    """(time, command, node) of the NMT frames (id 0x000, 2 bytes; node 0: all)."""
    return [(f.t_s, f.data[0], f.data[1]) for f in frames if f.can_id == 0 and len(f.data) == 2]


def syncs(frames: list[Frame]) -> list[float]:
    return [f.t_s for f in frames if f.can_id == 0x080 and not f.data]


def sdo_writes(frames: list[Frame]) -> list[SdoWrite]:
    """Expedited SDO download requests (client → server 0x600 + node; ccs 1, e = 1, s = 1)."""
    out = []
    for f in frames:
        if 0x601 <= f.can_id <= 0x67F and len(f.data) == 8 and f.data[0] & 0xE3 == 0x23:
            n = 4 - ((f.data[0] >> 2) & 0x3)
            index, sub = struct.unpack_from("<HB", f.data, 1)
            out.append(SdoWrite(f.t_s, f.can_id - 0x600, index, sub, int.from_bytes(f.data[4 : 4 + n], "little")))
    return out


def sdo_aborts(frames: list[Frame]) -> list[tuple[int, int, int, int]]:
    """(node, index, sub, abort code) of every SDO abort a server sent (0x580 + node, command 0x80)."""
    out = []
    for f in frames:
        if 0x581 <= f.can_id <= 0x5FF and len(f.data) == 8 and f.data[0] == 0x80:
            index, sub, code = struct.unpack_from("<HBI", f.data, 1)
            out.append((f.can_id - 0x580, index, sub, code))
    return out


def rpdo1(frames: list[Frame], node: int) -> list[tuple[float, int, int]]:
    """(time, controlword, target position) of a node's RPDO1 (0x200 + node, u16 + i32)."""
    out = []
    for f in frames:
        if f.can_id == 0x200 + node and len(f.data) == 6:
            cw, target = struct.unpack("<Hi", f.data)
            out.append((f.t_s, cw, target))
    return out


def tpdo1(frames: list[Frame], node: int) -> list[tuple[float, int, int]]:
    """(time, statusword, position actual) of a node's TPDO1 (0x180 + node, u16 + i32 [+ i16])."""
    out = []
    for f in frames:
        if f.can_id == 0x180 + node and len(f.data) in (6, 8):
            sw, pos = struct.unpack_from("<Hi", f.data)
            out.append((f.t_s, sw, pos))
    return out


def heartbeats(frames: list[Frame], node: int) -> list[tuple[float, int]]:
    return [(f.t_s, f.data[0]) for f in frames if f.can_id == 0x700 + node and len(f.data) == 1]


def power_state(statusword: int) -> str:
    """CiA 402's table: the 0x4F-masked states first, then the 0x6F-masked ones."""
    for mask, value, name in (
        (0x4F, 0x00, "not ready to switch on"),
        (0x4F, 0x40, "switch on disabled"),
        (0x6F, 0x21, "ready to switch on"),
        (0x6F, 0x23, "switched on"),
        (0x6F, 0x27, "operation enabled"),
        (0x6F, 0x07, "quick stop active"),
        (0x4F, 0x0F, "fault reaction active"),
        (0x4F, 0x08, "fault"),
    ):
        if statusword & mask == value:
            return name
    return "undefined"


def changes(values: list[int]) -> list[int]:
    """The values with repeats in a row folded."""
    out: list[int] = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out
