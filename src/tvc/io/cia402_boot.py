"""Adapter: the CiA 402 drives' boot over CANopen (python canopen's RemoteNode and SDO client), at start-up.

In order, as an integrator expects (docs/cia402.md, "Boot"): NMT reset communication, then each node's boot-up
within ``boot_timeout_s`` (a node that misses it is reset again, ``boot_retries`` times); the identity (0x1018
vendor and product) and the device profile (0x1000: 402) against the configuration, the mode (0x6502); RPDO1 and
TPDO1 (invalidated, mapped, made synchronous, validated); modes of operation (0x6060), the software position
limits (0x607D) from the stroke and its margin, the quick stop option code (0x605A), the following-error window
and time (0x6065, 0x6066), the profile velocity in PP (0x6081), the heartbeat producer time (0x1017); then NMT
start, and each node's heartbeat reporting operational. Every refusal is a ``BootError`` naming the node, the
object and the SDO abort code.

Time comes from ``clock_ns`` and passes in ``pause(seconds)``: the monotonic clock and ``time.sleep`` on a bus,
the simulator's clock in virtual time (``VirtualBus``), where every SDO answer comes back within the request.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen
from canopen import SdoAbortedError, SdoCommunicationError

from tvc.config import Config, data_path
from tvc.errors import TvcError
from tvc.protocol import cia402 as co
from tvc.protocol import cia402_objects as objects

_POLL_S = 0.005


class BootError(TvcError):
    """A drive refused or missed a step of the boot: ``node``, ``what`` (the object, e.g. "0x607D:01")."""

    def __init__(self, node: int, what: str, detail: str) -> None:
        self.node = node
        self.what = what
        super().__init__(f"CiA 402 node {node}, {what}: {detail}")


@dataclass(frozen=True)
class NodeBooted:
    node: int
    vendor_id: int
    product_code: int
    revision: int
    serial: int
    boot_up_s: float  # from the first NMT reset communication to its boot-up
    attempts: int


@dataclass(frozen=True)
class BootReport:
    nodes: tuple[NodeBooted, ...]
    duration_s: float


def eds_file(name: str) -> str:
    return name if name.startswith("/") else str(data_path(name))


class VirtualBus(can.BusABC):
    """A python-can bus to a simulator in virtual time: ``deliver(id, data)`` takes a frame and returns the frames
    it answers at once (an SDO response); ``advance(seconds)`` runs the simulator on and returns what it sent."""

    def __init__(
        self,
        deliver: Callable[[int, bytes], list[tuple[int, bytes]]],
        advance: Callable[[float], list[tuple[int, bytes]]],
    ) -> None:
        self._deliver = deliver
        self._advance = advance
        self.network: canopen.Network | None = None
        super().__init__(channel="virtual-time")
        self._is_shutdown = True  # nothing to shut down: no socket, no thread

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        answers = self._deliver(msg.arbitration_id, bytes(msg.data))
        self._notify(answers)

    def pause(self, seconds: float) -> None:
        self._notify(self._advance(seconds))

    def _notify(self, frames: list[tuple[int, bytes]]) -> None:
        if self.network is not None:
            for aid, data in frames:
                self.network.notify(aid, bytearray(data), 0.0)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


class Cia402Boot:
    def __init__(
        self,
        cfg: Config,
        network: canopen.Network,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        pause: Callable[[float], None] = time.sleep,
    ) -> None:
        self.cfg = cfg
        self.c = cfg.actuators.cia402
        self.network = network
        self.clock_ns = clock_ns
        self.pause = pause
        self.node_ids = cfg.can.node_ids
        self.nodes: list[tuple[int, canopen.RemoteNode]] = []
        self._boot_up_ns: dict[int, int] = {}
        self._nmt: dict[int, int] = {}

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = can_id - co.HEARTBEAT_BASE
        if data:
            self._nmt[node] = data[0] & 0x7F
            if data[0] == 0:
                self._boot_up_ns[node] = self.clock_ns()

    def run(self) -> BootReport:
        start = self.clock_ns()
        for leg, node_id in enumerate(self.node_ids):
            try:
                node = canopen.RemoteNode(node_id, eds_file(self.c.eds[leg]))
            except (OSError, ValueError, KeyError) as exc:
                raise BootError(node_id, "EDS", f"{self.c.eds[leg]!r} does not load: {exc}") from exc
            node.sdo.RESPONSE_TIMEOUT = self.c.sdo_timeout_s
            self.network.add_node(node)
            self.network.subscribe(co.HEARTBEAT_BASE + node_id, self._on_heartbeat)
            self.nodes.append((node_id, node))
        attempts = self._boot_up(start)
        booted = []
        for leg, (node_id, node) in enumerate(self.nodes):
            booted.append(self._configure(leg, node_id, node, start, attempts[node_id]))
        for _, node in self.nodes:
            node.nmt.send_command(co.Nmt.START)
        self._wait_operational()
        return BootReport(tuple(booted), (self.clock_ns() - start) / 1e9)

    def _wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        end = self.clock_ns() + int(timeout_s * 1e9)
        while not done():
            if self.clock_ns() >= end:
                return False
            self.pause(_POLL_S)
        return True

    def _boot_up(self, start: int) -> dict[int, int]:
        """NMT reset communication to all, then to each node still silent, until all booted or the retries ran out."""
        attempts = {n: 0 for n in self.node_ids}
        missing = list(self.node_ids)
        for attempt in range(self.c.boot_retries + 1):
            if attempt == 0:
                self.network.nmt.send_command(co.Nmt.RESET_COMMUNICATION)
            else:
                for node_id, node in self.nodes:
                    if node_id in missing:
                        node.nmt.send_command(co.Nmt.RESET_COMMUNICATION)
            for n in missing:
                attempts[n] += 1
            self._wait(self._booted(tuple(missing), start), self.c.boot_timeout_s)
            missing = [n for n in missing if self._boot_up_ns.get(n, -1) < start]
            if not missing:
                return attempts
        raise BootError(
            missing[0],
            "boot-up",
            f"no boot-up within {self.c.boot_timeout_s:g} s of NMT reset communication, {self.c.boot_retries + 1} "
            f"attempts (nodes not heard: {missing})",
        )

    def _booted(self, nodes: tuple[int, ...], since_ns: int) -> Callable[[], bool]:
        return lambda: all(self._boot_up_ns.get(n, -1) >= since_ns for n in nodes)

    def _read(self, n: int, node: canopen.RemoteNode, index: int, sub: int = 0) -> int:
        try:
            value = node.sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise BootError(n, f"0x{index:04X}:{sub:02X}", f"read refused, SDO abort 0x{exc.code:08X} ({exc})") from exc
        except SdoCommunicationError as exc:
            raise BootError(n, f"0x{index:04X}:{sub:02X}", f"no SDO answer within {self.c.sdo_timeout_s:g} s") from exc
        return int.from_bytes(value, "little")

    def _write(self, n: int, node: canopen.RemoteNode, index: int, sub: int, value: int) -> None:
        try:
            obj = node.object_dictionary[index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
            node.sdo.download(index, sub, var.encode_raw(value))
        except KeyError as exc:
            raise BootError(n, f"0x{index:04X}:{sub:02X}", "not in the node's EDS") from exc
        except SdoAbortedError as exc:
            raise BootError(
                n, f"0x{index:04X}:{sub:02X}", f"write of {value} refused, SDO abort 0x{exc.code:08X} ({exc})"
            ) from exc
        except SdoCommunicationError as exc:
            raise BootError(n, f"0x{index:04X}:{sub:02X}", f"no SDO answer within {self.c.sdo_timeout_s:g} s") from exc

    def _configure(self, leg: int, n: int, node: canopen.RemoteNode, start: int, attempts: int) -> NodeBooted:
        """The identity read and checked, then the configuration written (``tvc.protocol.cia402_objects``: the same
        objects a drive that resets at run time is re-booted with)."""
        read = {}
        for obj in objects.IDENTITY:
            value = read[(obj.index, obj.sub)] = self._read(n, node, obj.index, obj.sub)
            refusal = objects.check(self.cfg, obj, value)
            if refusal is not None:
                raise BootError(n, obj.name, refusal)
        for obj in objects.configuration(self.cfg, leg, n):
            assert obj.value is not None
            self._write(n, node, obj.index, obj.sub, obj.value)
        vendor, product, revision, serial = (read[(0x1018, k)] for k in (1, 2, 3, 4))
        return NodeBooted(n, vendor, product, revision, serial, (self._boot_up_ns[n] - start) / 1e9, attempts)

    def _wait_operational(self) -> None:
        ids = self.node_ids
        self._nmt.clear()
        ok = self._wait(lambda: all(self._nmt.get(n) == co.NmtState.OPERATIONAL for n in ids), self.c.boot_timeout_s)
        if not ok:
            late = next(n for n in ids if self._nmt.get(n) != co.NmtState.OPERATIONAL)
            raise BootError(late, "NMT start", f"no heartbeat reporting operational within {self.c.boot_timeout_s:g} s")


def boot_on_bus(cfg: Config, interface: str, channel: str) -> BootReport:
    """Boot the drives on a python-can bus of its own (closed afterwards: the driver's CAN adapter takes over)."""
    from tvc.io.can_adapter import open_bus

    network = canopen.Network(open_bus(interface, channel))
    network.connect()
    try:
        return Cia402Boot(cfg, network).run()
    finally:
        network.disconnect()


def boot_virtual(
    cfg: Config,
    deliver: Callable[[int, bytes], list[tuple[int, bytes]]],
    advance: Callable[[float], list[tuple[int, bytes]]],
    clock_ns: Callable[[], int],
) -> BootReport:
    """Boot simulated drives in virtual time (``VirtualBus``)."""
    bus = VirtualBus(deliver, advance)
    network = canopen.Network(bus)
    bus.network = network
    return Cia402Boot(cfg, network, clock_ns, bus.pause).run()
