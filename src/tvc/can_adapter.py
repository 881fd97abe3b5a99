"""Adapter: the actuators' CAN bus. Receives into ``BusState``, sends a tick's frames, never raises into the loop.

``send`` failures (python-can raises ``CanOperationError`` at once on ENOBUFS, #2004) are counted and the
frame is dropped: the next tick sends fresh targets anyway. A bus that fails to receive (interface down or
gone) is closed and reopened at most once a second. ``bus_ok`` turns false after sends have failed
continuously for ``_BUS_DOWN_S``; the supervisor then applies its ``bus_error`` action.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from tvc.bus_state import BusState
from tvc.log import EventLog

_BUS_DOWN_S = 0.1
_REOPEN_S = 1.0


class ActuatorBus:
    def __init__(self, open_bus: Callable[[], can.BusABC], state: BusState, log: EventLog,
                 raw_sink: Callable[[can.Message, bool], None] | None = None) -> None:
        self._open = open_bus
        self.state = state
        self.log = log
        self.raw_sink = raw_sink  # (message, sent) for the recorder; must not block
        self.bus: can.BusABC | None = None
        self.send_errors = 0
        self.recv_errors = 0
        self.reopens = 0
        self._last_send_ok_ns = time.monotonic_ns()
        self._failing_since_ns: int | None = None
        self._next_open_ns = 0
        self._ensure_open()

    def _ensure_open(self) -> bool:
        if self.bus is not None:
            return True
        now = time.monotonic_ns()
        if now < self._next_open_ns:
            return False
        self._next_open_ns = now + int(_REOPEN_S * 1e9)
        try:
            self.bus = self._open()
            self.reopens += 1
            if self.reopens > 1:
                self.log.event("can_reopened", reopens=self.reopens - 1)
            return True
        except (can.CanError, OSError, ValueError) as exc:
            self.log.event("can_open_failed", level="error", error=str(exc))
            return False

    def _drop_bus(self, exc: Exception) -> None:
        self.recv_errors += 1
        self.log.event("can_receive_failed", level="error", error=str(exc), count=self.recv_errors)
        try:
            if self.bus is not None:
                self.bus.shutdown()
        except (can.CanError, OSError):
            pass
        self.bus = None

    def receive_until(self, deadline_ns: int) -> None:
        """Take every frame that arrives before the deadline (this is also how the loop waits)."""
        now = time.monotonic_ns()
        while True:
            remaining = deadline_ns - now
            if not self._ensure_open():
                if remaining > 0:
                    time.sleep(min(remaining / 1e9, 0.01))
                    now = time.monotonic_ns()
                    continue
                return
            assert self.bus is not None
            try:
                msg = self.bus.recv(timeout=max(remaining, 0) / 1e9)
            except (can.CanError, OSError) as exc:
                self._drop_bus(exc)
                now = time.monotonic_ns()
                continue
            now = time.monotonic_ns()  # one clock read per wake: in some kernels (UML) a read is a system call
            if msg is None:
                if remaining <= 0 or now >= deadline_ns:
                    return
                continue
            self.state.ingest(msg.arbitration_id, bytes(msg.data), now, msg.is_extended_id,
                              msg.is_error_frame, msg.is_remote_frame, frame_time_s=msg.timestamp)
            if self.raw_sink is not None:
                self.raw_sink(msg, False)
            if now >= deadline_ns:
                return

    def send(self, frames: list[tuple[int, bytes]]) -> None:
        now = time.monotonic_ns()
        for arbitration_id, data in frames:
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            if not self._ensure_open():
                self._failed(now, "bus not open")
                continue
            assert self.bus is not None
            try:
                self.bus.send(msg, timeout=0)
            except (can.CanError, OSError) as exc:
                self._failed(now, str(exc))
                continue
            self._last_send_ok_ns = now
            self._failing_since_ns = None
            if self.raw_sink is not None:
                self.raw_sink(msg, True)

    def _failed(self, now: int, error: str) -> None:
        self.send_errors += 1
        if self._failing_since_ns is None:
            self._failing_since_ns = now
        if self.send_errors in (1, 10, 100) or self.send_errors % 1000 == 0:
            self.log.event("can_send_failed", level="warning", count=self.send_errors, error=error)

    @property
    def bus_ok(self) -> bool:
        return self._failing_since_ns is None or time.monotonic_ns() - self._failing_since_ns < _BUS_DOWN_S * 1e9

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
