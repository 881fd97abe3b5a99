"""The objects a CiA 402 drive is configured with, pure: the reads the boot checks and the writes it makes, from the
configuration, and the expedited SDO frames (CiA 301) that carry them.

One list for both: the boot at start-up (``tvc.io.cia402_boot``, python canopen's SDO client, values encoded by the
drive's EDS) and the re-boot of one drive that reset at run time (``tvc.control.cia402_bus``, one expedited SDO a
tick, values encoded at the size of their CiA 301/402 data type, ``SdoObject.size``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from tvc.config import Config
from tvc.protocol import cia402 as co

SDO_ABORTS = {
    0x05040000: "SDO protocol timed out",
    0x06010000: "unsupported access to an object",
    0x06010002: "attempt to write a read only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed PDO length",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "value range of parameter exceeded",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000022: "data cannot be transferred or stored to the application because of the present device state",
}


@dataclass(frozen=True, slots=True)
class SdoObject:
    """One object of the configuration: a write of ``value``, or a read (``value`` None) checked by ``check``."""

    index: int
    sub: int
    value: int | None
    size: int = 4  # bytes: the object's data type (u8/i8 1, u16/i16 2, u32/i32 4)

    @property
    def name(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


IDENTITY = (
    SdoObject(0x1000, 0, None),  # device type: profile 402
    SdoObject(0x1018, 1, None),  # vendor id
    SdoObject(0x1018, 2, None),  # product code
    SdoObject(0x1018, 3, None),  # revision (logged)
    SdoObject(0x1018, 4, None),  # serial (logged)
    SdoObject(co.OD_SUPPORTED_MODES, 0, None),
)


def mode_of(cfg: Config) -> co.Mode:
    return co.Mode.CYCLIC_SYNC_POSITION if cfg.actuators.cia402.mode == "csp" else co.Mode.PROFILE_POSITION


def check(cfg: Config, obj: SdoObject, value: int) -> str | None:
    """Why a value read at boot refuses the drive (None: it is accepted)."""
    c = cfg.actuators.cia402
    key = (obj.index, obj.sub)
    if key == (0x1000, 0) and value & 0xFFFF != 402:
        return f"device type 0x{value:08X} is not a CiA 402 drive (profile {value & 0xFFFF})"
    if key == (0x1018, 1) and value != c.vendor_id:
        return f"vendor id 0x{value:08X}, configured 0x{c.vendor_id:08X}"
    if key == (0x1018, 2) and value != c.product_code:
        return f"product code 0x{value:08X}, configured 0x{c.product_code:08X}"
    mode = mode_of(cfg)
    if key == (co.OD_SUPPORTED_MODES, 0) and not value & (1 << (mode - 1)):
        return f"supported modes 0x{value:08X} lack mode {int(mode)} ({c.mode})"
    return None


def configuration(cfg: Config, leg: int, node: int) -> tuple[SdoObject, ...]:
    """The writes, in order (docs/cia402.md, "The boot"): RPDO1 and TPDO1 (invalidated, mapped, synchronous, the RPDO's
    deadline with ``control.actuator_watchdog_ms``, validated), the mode, 0x607D from the stroke and its margin, the
    quick stop option, the following-error window and time, PP's velocity, the heartbeat producer."""
    c = cfg.actuators.cia402
    out: list[SdoObject] = []
    tpdo_map = co.TPDO1_MAP if c.rated_force_n[leg] else co.TPDO1_MAP_NO_FORCE
    for comm, mapping, base, entries in (
        (0x1400, 0x1600, co.RPDO1_BASE, co.RPDO1_MAP),
        (0x1800, 0x1A00, co.TPDO1_BASE, tpdo_map),
    ):
        out.append(SdoObject(comm, 1, 0x80000000 | (base + node)))  # invalid while mapped
        out.append(SdoObject(mapping, 0, 0, 1))
        out += [SdoObject(mapping, k, co.map_entry(*entry)) for k, entry in enumerate(entries, 1)]
        out.append(SdoObject(mapping, 0, len(entries), 1))
        out.append(SdoObject(comm, 2, 1, 1))  # synchronous: every SYNC
        if comm == 0x1400 and cfg.control.actuator_watchdog_ms:  # the RPDO's deadline (CiA 301 event timer)
            out.append(SdoObject(comm, 5, cfg.control.actuator_watchdog_ms, 2))
        out.append(SdoObject(comm, 1, base + node))
    scale = co.Scale(c.increments_per_mm[leg], c.offset_mm[leg], c.direction[leg], c.rated_force_n[leg])
    lim = cfg.limits
    lo, hi = scale.limits(lim.stroke_min_mm - c.limit_margin_mm, lim.stroke_max_mm + c.limit_margin_mm)
    mode = mode_of(cfg)
    out += [
        SdoObject(co.OD_MODES, 0, int(mode), 1),
        SdoObject(co.OD_SOFTWARE_LIMIT, 1, lo),
        SdoObject(co.OD_SOFTWARE_LIMIT, 2, hi),
        SdoObject(co.OD_QUICK_STOP_OPTION, 0, c.quick_stop_option_code, 2),
        SdoObject(co.OD_FOLLOWING_WINDOW, 0, round(c.following_error_window_mm * c.increments_per_mm[leg])),
        SdoObject(co.OD_FOLLOWING_TIMEOUT, 0, c.following_error_timeout_ms, 2),
    ]
    if mode == co.Mode.PROFILE_POSITION:
        out.append(SdoObject(co.OD_PROFILE_VELOCITY, 0, round(c.pp_velocity_mm_s * c.increments_per_mm[leg])))
    out.append(SdoObject(0x1017, 0, c.heartbeat_producer_ms, 2))
    return tuple(out)


# ---------------------------------------------------------------- expedited SDO (CiA 301 7.2.4)
_SDO = struct.Struct("<BHB4s")


def sdo_request(node: int, obj: SdoObject) -> tuple[int, bytes]:
    """The client's request: an expedited download of ``obj.value`` in ``obj.size`` bytes, or an upload."""
    if obj.value is None:
        return co.SDO_RX_BASE + node, _SDO.pack(0x40, obj.index, obj.sub, b"\0" * 4)
    raw = (obj.value & ((1 << (8 * obj.size)) - 1)).to_bytes(obj.size, "little")
    command = 0x23 | ((4 - obj.size) << 2)  # download, expedited, size indicated
    return co.SDO_RX_BASE + node, _SDO.pack(command, obj.index, obj.sub, raw.ljust(4, b"\0"))


@dataclass(frozen=True, slots=True)
class SdoAnswer:
    """A server's answer: ``kind`` "download" (acknowledged), "upload" (``value``), "abort" (``abort_code``), or
    "unsupported" (a segmented upload, a block transfer: not used here)."""

    index: int
    sub: int
    kind: str
    value: int = 0
    abort_code: int = 0

    @property
    def abort_text(self) -> str:
        return SDO_ABORTS.get(self.abort_code, "abort code not known here")


def decode_sdo_answer(data: bytes) -> SdoAnswer:
    """A server → client frame (0x580 + node) of 8 bytes; ``ValueError`` otherwise."""
    if len(data) != 8:
        raise ValueError(f"SDO answer of {len(data)} bytes")
    command, index, sub, raw = _SDO.unpack(data)
    if command == 0x80:
        return SdoAnswer(index, sub, "abort", abort_code=int.from_bytes(raw, "little"))
    if command == 0x60:
        return SdoAnswer(index, sub, "download")
    if command & 0xE2 == 0x42:  # upload, expedited
        n = 4 - ((command >> 2) & 0x3) if command & 0x01 else 4
        return SdoAnswer(index, sub, "upload", value=int.from_bytes(raw[:n], "little"))
    return SdoAnswer(index, sub, "unsupported")
