"""systemd's notify protocol, stdlib only: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1 as AF_UNIX datagrams."""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends to ``$NOTIFY_SOCKET`` (a leading '@' is the abstract namespace); does nothing without it."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + path[1:]) if path.startswith("@") else path
        self.errors = 0
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        mine = pid is None or pid == str(os.getpid())
        self.watchdog_interval_s = int(usec) / 1e6 if usec and usec.isdigit() and mine else None
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            # never block the control loop: a receiver that does not read fills its queue, and a blocking
            # sendto on a full AF_UNIX datagram socket would wait for it
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, **fields: str) -> bool:
        """notify(READY="1", STATUS="active"): one datagram with ``KEY=value`` lines."""
        if self._sock is None:
            return False
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            self._sock.sendto(msg, self.address)
            return True
        except OSError:
            self.errors += 1
            return False

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
