"""Adapter: frames on and off a python-can bus with as few system calls and wakes as the bus allows.

On SocketCAN, ``FrameIO`` uses python-can's raw socket itself, non-blocking, through python-can's own
``capture_message`` and ``build_can_frame``: one system call per frame (recvmsg or send) instead of
python-can's select plus recvmsg, or clock read plus select plus send. ``wait`` is one select on the
socket. Any other python-can bus (``virtual`` in the unit tests) goes through ``recv``/``send``. Both the
driver's ``ActuatorBus`` and firmware_sim's runner use it: on a kernel where every system call and wake
is expensive (user-mode Linux) this is most of their cost.
"""

from __future__ import annotations

import errno
import select
import socket

import can

try:
    from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame, capture_message

    HAVE_SOCKETCAN = True
except (ImportError, AttributeError):  # not Linux: no SocketCAN
    HAVE_SOCKETCAN = False


class FrameIO:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._sock: socket.socket | None = None
        self._pending: can.Message | None = None  # taken by ``wait`` on a generic bus
        if HAVE_SOCKETCAN and isinstance(bus, SocketcanBus):
            self._sock = bus.socket
            self._sock.setblocking(False)

    def wait(self, timeout_s: float) -> bool:
        """Block until a frame can be read or ``timeout_s`` passed; true if one can."""
        if self._pending is not None:
            return True
        if self._sock is not None:
            return bool(select.select([self._sock], [], [], max(timeout_s, 0.0))[0])
        self._pending = self.bus.recv(timeout=max(timeout_s, 0.0))
        return self._pending is not None

    def recv_nowait(self) -> can.Message | None:
        """The next received frame, or None when there is none; raises ``can.CanError``/``OSError``."""
        if self._pending is not None:
            msg, self._pending = self._pending, None
            return msg
        if self._sock is None:
            return self.bus.recv(timeout=0.0)
        try:
            return capture_message(self._sock)
        except can.CanOperationError as exc:
            if exc.error_code in (errno.EAGAIN, errno.EWOULDBLOCK):
                return None
            raise

    def send(self, msg: can.Message) -> None:
        """Send at once or raise ``can.CanOperationError`` (ENOBUFS on a full queue, ENETDOWN with the
        interface down), as python-can's own send does."""
        if self._sock is None:
            self.bus.send(msg, timeout=0)
            return
        try:
            self._sock.send(build_can_frame(msg))
        except OSError as exc:
            raise can.CanOperationError(f"send failed: {exc.strerror}", exc.errno) from exc
