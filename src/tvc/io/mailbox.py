"""The setpoints' handoff: any thread puts, the control tick takes the newest, under a brief lock.

Every source (MAVLink, the local scripted source of the demo and tests) validates what it gets
(``tvc.control.setpoint.validate``) and puts a ``Setpoint`` here; the control tick reads only the newest one. A
flood of setpoints therefore costs nothing in the tick: older ones are overwritten and counted.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable

from tvc.control.setpoint import Setpoint, validate
from tvc.control.status import Counts
from tvc.errors import InputError
from tvc.io.counts import SetpointCounts


class SetpointMailbox:
    """The newest valid setpoint, handed from any thread to the control tick under a brief lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: Setpoint | None = None
        self.accepted = 0
        self.superseded = 0
        self.rejected: Counter[str] = Counter()
        self.listeners: list[Callable[[Setpoint], None]] = []  # e.g. the recorder: every setpoint as received

    def put(self, sp: Setpoint) -> bool:
        try:
            validate(sp)
        except InputError:
            self.reject(f"{sp.origin}_invalid")
            return False
        with self._lock:
            if self._latest is not None:
                self.superseded += 1
            self._latest = sp
            self.accepted += 1
        for listener in self.listeners:
            listener(sp)
        return True

    def reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1

    def latest(self) -> Setpoint | None:
        with self._lock:
            return self._latest

    def counts(self) -> SetpointCounts:
        with self._lock:
            return SetpointCounts(self.accepted, self.superseded, Counts.of(self.rejected))
