"""Structured logging: one JSON object per event on stderr (journald keeps it as one line)."""

from __future__ import annotations

import json
import sys
import time
from typing import Any, TextIO


class EventLog:
    def __init__(self, component: str, stream: TextIO | None = None) -> None:
        self.component = component
        self.stream = stream

    def event(self, event: str, level: str = "info", **fields: Any) -> None:
        record = {"t_mono_s": round(time.monotonic(), 6), "level": level, "component": self.component, "event": event}
        record.update(fields)
        stream = self.stream or sys.stderr
        try:
            stream.write(json.dumps(record, default=str) + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass  # a closed or full stderr must never take the process down
