"""What every part of the gimbal device shares, as ``AP_Mount_Backend`` is to ArduPilot's mount drivers.

The protocol object and the link, the counters (one ``Counter``, fixed names), the clock, the rate-limited
refusal log, the addressing rule and the address of the datagram being handled (answers go there only).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any, Protocol

from tvc.config import Config
from tvc.io.log import LIMITED_INTERVAL_S, EventLog
from tvc.io.mavlink import shim
from tvc.io.mavlink.link import Address, Link

Clock = Callable[[], int]  # monotonic ns


class Addressed(Protocol):
    """A message with a target (commands, setpoints, vehicle state, the parameter protocol)."""

    target_system: int
    target_component: int


def finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class Backend:
    def __init__(
        self,
        cfg: Config,
        link: Link,
        mav: shim.Protocol,
        log: EventLog,
        clock: Clock,
        on_error: Callable[[BaseException], None] = lambda exc: None,
    ) -> None:
        self.cfg = cfg
        self.mcfg = cfg.mavlink
        self.link = link
        self.mav = mav
        self.log = log
        self.clock = clock
        self.on_error = on_error  # an exception caught and survived (the worker's ``_note_error``)
        self.counters: Counter[str] = Counter(internal_errors=0)  # internal_errors: a handler raised (always shown)
        self.started_ns = clock()
        self.sender: Address | None = None  # the address of the datagram being handled
        self.refusal_log_interval_s = LIMITED_INTERVAL_S  # one log record per refusal reason at most this often

    def boot_ms(self) -> int:
        return (self.clock() - self.started_ns) // 1_000_000 & 0xFFFFFFFF

    def for_me(self, msg: Addressed) -> bool:
        """Addressed to this system and component (or broadcast)? Others are ignored and counted."""
        mine = msg.target_system in (0, self.mcfg.system_id) and msg.target_component in (0, self.mcfg.component_id)
        if not mine:
            self.refused("not_for_me", system=msg.target_system, component=msg.target_component)
        return mine

    def refused(self, reason: str, event: str = "mavlink_input_refused", level: str = "warning", **fields: Any) -> None:
        """Count refused input under ``reason`` and log it rate-limited per reason (``EventLog.limited``)."""
        self.counters[reason] += 1
        self.log.limited(f"mavlink_{reason}", event, level=level, interval_s=self.refusal_log_interval_s, **fields)

    def reply(self) -> AbstractContextManager[None]:
        """Sends within go to the sender of the message being handled only."""
        return self.link.replying(self.sender)

    def send(self, fn: Callable[[], None]) -> None:
        """Send with ``fn``; a link that is down is counted and logged, and tried again next time."""
        try:
            fn()
        except OSError as exc:
            self.counters["send_errors"] += 1
            self.on_error(exc)
            self.log.limited("mavlink_send_failed", "mavlink_send_failed", error=str(exc))
