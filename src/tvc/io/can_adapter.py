"""Adapter: the actuators' CAN bus. Hands the frames received to the loop, sends a step's frames, never raises into it.

Frames go through ``can_io.FrameIO`` (one system call per frame on SocketCAN; a ``can.Message`` is built for a sent
frame only when the recorder takes the raw frames, ``raw_sink``).

``send`` failures (python-can raises ``CanOperationError`` at once on ENOBUFS, #2004) are counted and the
frame is dropped: the next tick sends fresh targets anyway. A bus that fails to receive (interface down or
gone) is closed and reopened at most once a second. ``bus_ok`` turns false after sends have failed
continuously for ``_BUS_DOWN_S``; the supervisor then applies its ``bus_error`` action.

The CAN side has no thread of its own: the loop calls it. Its health (``health``, named ``can``) is for the
service's supervisor: progress is each receive and send that returned (a call blocked in the bus stops it: the
CAN side is wedged), and an exception other than python-can's and the system's, which the loop catches and hands
to ``escaped``, makes it dead (the bus is closed and reopened; the fault stays until the service restarts).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from tvc.control.driver import RxFrame
from tvc.errors import InputError
from tvc.io.can_io import FrameIO
from tvc.io.log import EventLog
from tvc.io.worker import WorkerHealth

_BUS_DOWN_S = 0.1
_REOPEN_S = 1.0
_DRAIN_MAX = 256


def open_bus(interface: str, channel: str) -> can.BusABC:
    """A python-can bus; ``udp_multicast`` is refused (it would send the bus's frames off this machine)."""
    if interface == "udp_multicast":
        raise InputError("the udp_multicast interface would leave this machine; use socketcan or virtual")
    return can.Bus(interface=interface, channel=channel)


def send_once(interface: str, channel: str, frames: list[tuple[int, bytes]]) -> None:
    """Open the bus, send these (arbitration id, data) frames, close it: a tool's one-off frames, such as the
    demo's simulator loads."""
    bus = open_bus(interface, channel)
    try:
        for arbitration_id, data in frames:
            bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    finally:
        bus.shutdown()


class ActuatorBus:
    def __init__(
        self,
        open_bus: Callable[[], can.BusABC],
        log: EventLog,
        raw_sink: Callable[[can.Message, bool], None] | None = None,
    ) -> None:
        self._open = open_bus
        self.log = log
        self.raw_sink = raw_sink  # (message, sent) for the recorder; must not block
        self.bus: can.BusABC | None = None
        self.io: FrameIO | None = None
        self.send_errors = 0
        self.recv_errors = 0
        self.reopens = 0
        self._failing_since_ns: int | None = None
        self._next_open_ns = 0
        self._progress_ns: int | None = None  # None while the loop does not run: not judged
        self._escaped: str | None = None  # the exception that escaped a call, once one did
        self._error: str | None = None  # the last error a call caught and survived (a failed receive or send)
        self._errors = 0
        self._ensure_open(time.monotonic_ns())

    def health(self) -> WorkerHealth:
        """The CAN side's health (a snapshot, safe from any thread)."""
        return WorkerHealth("can", self._escaped is None, self._escaped or self._error, self._progress_ns, self._errors)

    def idle(self) -> None:
        """The loop ended: no progress is expected any more."""
        self._progress_ns = None

    def escaped(self, exc: BaseException) -> None:
        """An exception escaped ``receive_until`` or ``send`` (the loop caught it): the CAN side is dead; its bus is
        closed, to be reopened."""
        self._errors += 1
        self._escaped = f"{type(exc).__name__}: {exc}"
        self.log.limited("can_side_failed", "can_side_failed", level="error", error=self._escaped)
        try:
            if self.bus is not None:
                self.bus.shutdown()
        except Exception:
            pass
        self.bus = None
        self.io = None

    def _ensure_open(self, now_ns: int) -> bool:
        if self.bus is not None:
            return True
        if now_ns < self._next_open_ns:
            return False
        self._next_open_ns = now_ns + int(_REOPEN_S * 1e9)
        try:
            self.bus = self._open()
            self.io = FrameIO(self.bus)
            self.reopens += 1
            if self.reopens > 1:
                self.log.event("can_reopened", reopens=self.reopens - 1)
            return True
        except (can.CanError, OSError, ValueError) as exc:
            self.log.event("can_open_failed", level="error", error=str(exc))
            return False

    def counters(self) -> dict[str, int]:
        """What went wrong on the bus itself besides failed sends (``can_send_errors``) and the error frames the
        driver counts: failed receives, reopens."""
        return {"receive_errors": self.recv_errors, "reopens": max(0, self.reopens - 1)}

    def _drop_bus(self, exc: Exception) -> None:
        self.recv_errors += 1
        self._errors += 1
        self._error = f"{type(exc).__name__}: {exc}"
        self.log.event("can_receive_failed", level="error", error=str(exc), count=self.recv_errors)
        try:
            if self.bus is not None:
                self.bus.shutdown()
        except (can.CanError, OSError):
            pass
        self.bus = None
        self.io = None

    def receive_until(self, deadline_ns: int, now_ns: int) -> tuple[int, list[RxFrame]]:
        """Sleep until the deadline, then take every frame that came meanwhile; return the clock at the wake
        and the frames.

        ``now_ns`` is the caller's latest clock reading. One wake and one clock read per tick, however many
        frames arrive: a frame is only used at the tick, and on some kernels (user-mode Linux) every wake and
        clock read is expensive. Frames are stamped with the wake time (at most one period late) and keep
        the bus's own receive time for rates. At most ``_DRAIN_MAX`` frames are taken per tick; a flood
        beyond that waits in the socket for the next tick.
        """
        now = now_ns
        if deadline_ns > now:
            time.sleep((deadline_ns - now) / 1e9)
            now = time.monotonic_ns()
        frames: list[RxFrame] = []
        if not self._ensure_open(now):
            self._progress_ns = now
            return now, frames
        assert self.io is not None
        raw_sink, recv = self.raw_sink, self.io.recv_nowait
        for _ in range(_DRAIN_MAX):
            try:
                msg = recv()
            except (can.CanError, OSError) as exc:
                self._drop_bus(exc)
                break
            if msg is None:
                break
            frames.append(
                RxFrame(
                    msg.arbitration_id,
                    bytes(msg.data),
                    now,
                    msg.is_extended_id,
                    msg.is_error_frame,
                    msg.is_remote_frame,
                    int(msg.timestamp * 1e9) if msg.timestamp else None,
                )
            )
            if raw_sink is not None:
                raw_sink(msg, False)
        self._progress_ns = now
        return now, frames

    def send(self, frames: tuple[tuple[int, bytes], ...] | list[tuple[int, bytes]], now_ns: int) -> None:
        self._send(frames, now_ns)
        self._progress_ns = now_ns

    def _send(self, frames: tuple[tuple[int, bytes], ...] | list[tuple[int, bytes]], now_ns: int) -> None:
        for arbitration_id, data in frames:
            if not self._ensure_open(now_ns):
                self._failed(now_ns, "bus not open")
                continue
            assert self.io is not None
            raw_sink = self.raw_sink
            try:
                if raw_sink is None:  # no message to build for the recorder: the frame's bytes go out as they are
                    self.io.send_frame(arbitration_id, data)
                else:
                    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
                    self.io.send(msg)
            except (can.CanError, OSError) as exc:
                self._failed(now_ns, str(exc))
                continue
            self._failing_since_ns = None
            if raw_sink is not None:
                raw_sink(msg, True)

    def _failed(self, now: int, error: str) -> None:
        self.send_errors += 1
        self._errors += 1
        self._error = error
        if self._failing_since_ns is None:
            self._failing_since_ns = now
        self.log.limited("can_send_failed", "can_send_failed", error=error)

    def bus_ok(self, now_ns: int) -> bool:
        return self._failing_since_ns is None or now_ns - self._failing_since_ns < _BUS_DOWN_S * 1e9

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
            self.io = None
