"""The MAVLink device's links: UDP one datagram at a time with a bounded set of live peers; tcp or serial as a stream.

- Each datagram is handed over on its own (with its sender), so the caller can parse it from a clean state:
  a malformed datagram (a header that claims more bytes than came, a signing flag without a signature)
  costs that datagram only.
- A sender becomes a peer only when the caller says it sent a valid MAVLink message (``heard``); a peer
  that has been silent for ``peer_timeout_s`` expires, but not while the device sheds a flood's input
  (``hold_peers``: its messages may be among those shed). At most ``max_peers`` are kept: while the table is
  full a new sender is refused (counted) and the peers that keep talking keep their place, so a flood of
  spoofed sources can neither evict the autopilot nor turn every send into hundreds of sends.
- ``write`` (what pymavlink's ``MAVLink.send`` calls) goes to the configured peers (the ``udpout``
  destination) and the live peers, or, inside ``replying(addr)``, to that one address only (the answer
  to a request goes to its sender).
- What the kernel drops because the socket's buffer was full (a flood the device leaves for later) is counted
  as ``kernel_dropped`` (Linux's SO_RXQ_OVFL: the socket's total so far).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Protocol

from tvc.io.mavlink import shim
from tvc.units import NS_PER_S

Address = tuple[str, int]
MAX_PEERS = 8
PEER_TIMEOUT_S = 5.0
_MAX_DATAGRAM = 65535
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: the drop count as ancillary data of every datagram
_ANCILLARY = socket.CMSG_SPACE(4)


class Link(Protocol):
    """What the device needs of a link."""

    counters: Counter[str]
    datagrams: bool

    def receive(self) -> tuple[bytes, Address | None] | None: ...
    def heard(self, addr: Address) -> None: ...
    def hold_peers(self, now_ns: int) -> None: ...
    def write(self, buf: bytes) -> None: ...
    def replying(self, addr: Address | None) -> AbstractContextManager[None]: ...
    def wait(self, timeout_s: float) -> None: ...
    def close(self) -> None: ...


class UdpLink:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listen) or ``udpout:HOST:PORT`` (send to a configured peer)."""

    datagrams = True

    def __init__(self, url: str, max_peers: int = MAX_PEERS, peer_timeout_s: float = PEER_TIMEOUT_S) -> None:
        scheme, _, rest = url.partition(":")
        host, _, port = rest.rpartition(":")
        self.max_peers = max_peers
        self.peer_timeout_ns = int(peer_timeout_s * NS_PER_S)
        self.counters: Counter[str] = Counter()
        self.peers: dict[Address, int] = {}  # address → last heard (monotonic ns)
        self.configured: tuple[Address, ...] = ()
        self._reply_to: Address | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if scheme in ("udpin", "udp"):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, int(port)))
        else:
            self.configured = ((socket.gethostbyname(host), int(port)),)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
            self.counters["kernel_dropped"] = 0
        except OSError:  # not Linux: the kernel's drops are not counted
            pass
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def receive(self) -> tuple[bytes, Address] | None:
        """The next datagram and its sender, or None when there is none."""
        try:
            data, ancillary, _, addr = self.sock.recvmsg(_MAX_DATAGRAM, _ANCILLARY)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):  # refused: an ICMP for an earlier send
            return None
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
                self.counters["kernel_dropped"] = struct.unpack("=I", value[:4])[0]
        return data, addr

    def wait(self, timeout_s: float) -> None:
        select.select([self.sock], [], [], timeout_s)

    def heard(self, addr: Address, now_ns: int | None = None) -> None:
        """``addr`` sent a valid message: refresh it, or add it if there is room after expiring the silent."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        if addr in self.peers:
            self.peers[addr] = now_ns
            return
        if len(self.peers) >= self.max_peers:
            self._expire(now_ns)
        if len(self.peers) >= self.max_peers:
            self.counters["peers_refused"] += 1
            return
        self.peers[addr] = now_ns
        self.counters["peers_added"] += 1

    def hold_peers(self, now_ns: int) -> None:
        """The device is shedding input (a flood): a peer's silence now may be the flood's doing, so no peer
        expires for it (each counts as heard now). The table stays bounded: new senders still need a free place."""
        for addr in self.peers:
            self.peers[addr] = now_ns

    def _expire(self, now_ns: int) -> None:
        for addr in [a for a, t in self.peers.items() if now_ns - t > self.peer_timeout_ns]:
            del self.peers[addr]
            self.counters["peers_expired"] += 1

    def targets(self, now_ns: int | None = None) -> list[Address]:
        if self._reply_to is not None:
            return [self._reply_to]
        self._expire(time.monotonic_ns() if now_ns is None else now_ns)
        return [*self.configured, *(a for a in self.peers if a not in self.configured)]

    def write(self, buf: bytes) -> None:
        for addr in self.targets():
            try:
                self.sock.sendto(buf, addr)
            except OSError:  # a full buffer or an unreachable peer: that send only
                self.counters["send_errors"] += 1

    @contextmanager
    def replying(self, addr: Address | None) -> Iterator[None]:
        """Within: every ``write`` goes to ``addr`` only (None: as usual)."""
        previous, self._reply_to = self._reply_to, addr
        try:
            yield
        finally:
            self._reply_to = previous

    def close(self) -> None:
        self.sock.close()


class StreamLink:
    """tcp or serial through pymavlink's ``mavfile`` (bytes only): a stream, so the parser keeps its state."""

    datagrams = False
    read_size = 280  # about one MAVLink 2 frame per read

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        self.conn = shim.stream_connection(url, system_id, component_id)
        self.counters: Counter[str] = Counter()

    def receive(self) -> tuple[bytes, Address | None] | None:
        data = self.conn.recv(self.read_size)
        return (bytes(data, "latin-1") if isinstance(data, str) else bytes(data), None) if data else None

    def heard(self, addr: Address) -> None:
        pass

    def hold_peers(self, now_ns: int) -> None:
        pass

    def write(self, buf: bytes) -> None:
        self.conn.write(buf)

    def replying(self, addr: Address | None) -> AbstractContextManager[None]:
        return nullcontext()

    def wait(self, timeout_s: float) -> None:
        self.conn.select(timeout_s)

    def close(self) -> None:
        self.conn.close()


def open_link(url: str, system_id: int, component_id: int) -> Link:
    """UDP for ``udpin:``/``udp:``/``udpout:``, else a stream (``tcp:HOST:PORT``, ``/dev/...,BAUD``)."""
    if url.split(":", 1)[0] in ("udpin", "udp", "udpout"):
        return UdpLink(url)
    return StreamLink(url, system_id, component_id)
