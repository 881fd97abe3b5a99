"""Plays a scripted setpoint source into the mailbox from its own thread, as an autopilot would."""

from __future__ import annotations

import time
from collections.abc import Callable

from tvc.control.setpoint import ScriptedSource
from tvc.io.mailbox import SetpointMailbox
from tvc.io.worker import Worker


class ScriptPlayer(Worker):
    """Plays a ScriptedSource into a mailbox from its own thread at ``rate_hz``, like an autopilot would."""

    thread_name = "script"

    def __init__(
        self, source: ScriptedSource, mailbox: SetpointMailbox, rate_hz: float, clock_ns: Callable[[], int] | None = None
    ) -> None:
        super().__init__()
        self.source = source
        self.mailbox = mailbox
        self.period_s = 1.0 / rate_hz
        self._clock = clock_ns or time.monotonic_ns
        self.started_ns = 0

    def _on_start(self) -> None:
        self.started_ns = self._clock()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self._beat()
            now = self._clock()
            sp = self.source.at((now - self.started_ns) / 1e9, now)
            if sp is not None:
                self.mailbox.put(sp)
