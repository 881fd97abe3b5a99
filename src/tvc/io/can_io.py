"""Adapter: frames on and off a python-can bus with as few system calls and wakes as the bus allows.

On SocketCAN, ``FrameIO`` uses python-can's raw socket itself, non-blocking, through python-can's own
``capture_message`` and ``build_can_frame``: one system call per frame (recvmsg or send) instead of
python-can's select plus recvmsg, or clock read plus select plus send. ``wait`` is one select on the
socket. Any other python-can bus (``virtual`` in the unit tests) goes through ``recv``/``send``. Both the
driver's ``ActuatorBus`` and firmware_sim's runner use it: on a kernel where every system call and wake
is expensive (user-mode Linux) this is most of their cost.

``send_frame`` sends a classical data frame from its id and bytes: on SocketCAN it packs ``struct can_frame``
itself (the bytes ``build_can_frame`` makes of the same frame, 0.3 µs instead of 3.2 µs with the ``can.Message``).
On python-can's ``virtual`` bus (``tvc run --with-sim``: the simulator in the process) a send gives each peer a
new message with the fields python-can's ``VirtualBus.send`` gives its copy, without its ``deepcopy`` of the message
(9.6 of the 11 µs of a send on this host), and ``recv_nowait`` takes from the bus's queue (python-can's ``recv``
adds a clock read, a lock and the check of filters, none set here: 2 µs a call).
"""

from __future__ import annotations

import errno
import queue
import select
import socket
import struct
import time
from collections.abc import Callable

import can
from can.interfaces.virtual import VirtualBus

try:
    from can.interfaces.socketcan.socketcan import SocketcanBus, build_can_frame, capture_message

    HAVE_SOCKETCAN = True
except (ImportError, AttributeError):  # not Linux: no SocketCAN
    HAVE_SOCKETCAN = False

_CAN_FRAME = struct.Struct("=IBB1xB8s")  # struct can_frame: can_id, len, flags, (reserved), len8_dlc, data


def can_frame(arbitration_id: int, data: bytes) -> bytes:
    """``struct can_frame`` of a classical data frame with an 11-bit id (``build_can_frame`` of the same message)."""
    return _CAN_FRAME.pack(arbitration_id, len(data), 0, len(data), data)


class FrameIO:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._sock: socket.socket | None = None
        self._pending: can.Message | None = None  # taken by ``wait`` on a generic bus
        self._virtual: VirtualBus | None = None
        if HAVE_SOCKETCAN and isinstance(bus, SocketcanBus):
            self._sock = bus.socket
            self._sock.setblocking(False)
        elif type(bus) is VirtualBus and all(
            hasattr(bus, a) for a in ("channel", "queue", "channel_id", "receive_own_messages", "preserve_timestamps")
        ):
            self._virtual = bus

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
        virtual = self._virtual
        if virtual is not None and virtual.filters is None:  # python-can's recv: a clock read, a lock, the filters
            if virtual.queue not in virtual.channel:
                raise can.CanOperationError("Cannot operate on a closed bus")
            try:
                return virtual.queue.get_nowait()
            except queue.Empty:
                return None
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
        if self._virtual is not None:
            self._send_virtual(msg.timestamp, lambda: _copy(msg))
        elif self._sock is None:
            self.bus.send(msg, timeout=0)
        else:
            self._send_raw(build_can_frame(msg))

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """``send`` of a classical data frame with an 11-bit id, without building a ``can.Message`` for SocketCAN."""
        if self._sock is not None:
            self._send_raw(can_frame(arbitration_id, data))
        elif self._virtual is not None:
            self._send_virtual(0.0, lambda: can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        else:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False), timeout=0)

    def _send_raw(self, frame: bytes) -> None:
        assert self._sock is not None
        try:
            self._sock.send(frame)
        except OSError as exc:
            raise can.CanOperationError(f"send failed: {exc.strerror}", exc.errno) from exc

    def _send_virtual(self, timestamp: float, make: Callable[[], can.Message]) -> None:
        """``VirtualBus.send(msg, timeout=0)``: every other bus on the channel gets its own message, stamped now
        (or with the message's own stamp, ``preserve_timestamps``), its channel and ``is_rx`` set."""
        bus = self._virtual
        assert bus is not None
        own = bus.queue
        if own not in bus.channel:  # shut down: its queue left the channel
            raise can.CanOperationError("Cannot operate on a closed bus")
        stamp = timestamp if bus.preserve_timestamps else time.time()
        all_sent = True
        for peer in bus.channel:
            if peer is own and not bus.receive_own_messages:
                continue
            msg = make()
            msg.timestamp, msg.channel, msg.is_rx = stamp, bus.channel_id, peer is not own
            try:
                peer.put_nowait(msg)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


def _copy(msg: can.Message) -> can.Message:
    """A new message with the fields of ``msg`` that ``deepcopy`` would copy (the stamp, channel and ``is_rx`` are set
    by the send)."""
    return can.Message(
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
        data=bytes(msg.data),  # its own bytes, as a deepcopy's
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )
