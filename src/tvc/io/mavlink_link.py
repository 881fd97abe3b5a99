"""The MAVLink device's UDP transport: one datagram at a time, output to a bounded set of live peers.

- Each datagram is handed over on its own (with its sender), so the caller can parse it from a clean state:
  a malformed datagram (a header that claims more bytes than came, a signing flag without a signature)
  costs that datagram only.
- A sender becomes a peer only when the caller says it sent a valid MAVLink message (``heard``); a peer
  that has been silent for ``peer_timeout_s`` expires. At most ``max_peers`` are kept: while the table is
  full a new sender is refused (counted) and the peers that keep talking keep their place, so a flood of
  spoofed sources can neither evict the autopilot nor turn every send into hundreds of sends.
- ``write`` (what pymavlink's ``MAVLink.send`` calls) goes to the configured peers (the ``udpout``
  destination) and the live peers, or, inside ``replying(addr)``, to that one address only (the answer
  to a request goes to its sender).
"""

from __future__ import annotations

import select
import socket
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

from tvc.units import NS_PER_S

Address = tuple[str, int]
MAX_PEERS = 8
PEER_TIMEOUT_S = 5.0
_MAX_DATAGRAM = 65535


class UdpLink:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listen) or ``udpout:HOST:PORT`` (send to a configured peer)."""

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
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def receive(self) -> tuple[bytes, Address] | None:
        """The next datagram and its sender, or None when there is none."""
        try:
            data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):  # refused: an ICMP for an earlier send
            return None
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
