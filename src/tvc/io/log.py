"""Structured logging: one JSON object per event on stderr (journald keeps it as one line).

``EventLog.limited`` is the one rate limit for repeated conditions (refused input, send errors): the first
occurrence of a reason is logged at once, then at most one record per ``interval_s`` for that reason,
carrying ``count`` (occurrences so far) and ``suppressed`` (how many were not logged since the last record).
The table of reasons is bounded: past ``MAX_REASONS`` distinct reasons the oldest is forgotten.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from typing import Any, TextIO

MAX_REASONS = 256
LIMITED_INTERVAL_S = 10.0


@dataclass
class _Limit:
    count: int = 0
    suppressed: int = 0
    next_ns: int = 0


class EventLog:
    def __init__(self, component: str, stream: TextIO | None = None) -> None:
        self.component = component
        self.stream = stream
        self._limits: dict[str, _Limit] = {}

    def event(self, event: str, level: str = "info", **fields: Any) -> None:
        record = {"t_mono_s": round(time.monotonic(), 6), "level": level, "component": self.component, "event": event}
        record.update(fields)
        stream = self.stream or sys.stderr
        try:
            stream.write(json.dumps(record, default=str) + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass  # a closed or full stderr must never take the process down

    def limited(
        self, reason: str, event: str, level: str = "warning", interval_s: float = LIMITED_INTERVAL_S, **fields: Any
    ) -> bool:
        """Log ``event`` for ``reason`` unless that reason was logged less than ``interval_s`` ago; True if logged."""
        now_ns = time.monotonic_ns()
        lim = self._limits.get(reason)
        if lim is None:
            if len(self._limits) >= MAX_REASONS:
                self._limits.pop(next(iter(self._limits)))
            lim = self._limits[reason] = _Limit()
        lim.count += 1
        if now_ns < lim.next_ns:
            lim.suppressed += 1
            return False
        self.event(event, level=level, reason=reason, count=lim.count, suppressed=lim.suppressed, **fields)
        lim.suppressed = 0
        lim.next_ns = now_ns + int(interval_s * 1e9)
        return True
