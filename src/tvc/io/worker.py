"""The one thread shape of the adapters: a daemon thread that runs ``_run`` until ``stop`` is asked.

``stop`` sets the stop event, waits for the thread at most ``stop_timeout_s`` (a thread stuck in a
library call must not hold up the service's exit) and then calls ``_after_stop``. ``_run`` loops on
``self._stop`` (``is_set`` or ``wait``); a subclass that needs set-up before the thread starts overrides
``_on_start``.
"""

from __future__ import annotations

import threading
from typing import Self


class Worker:
    thread_name = "worker"
    stop_timeout_s = 2.0

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Self:
        self._on_start()
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float | None = None) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.stop_timeout_s if timeout_s is None else timeout_s)
        self._after_stop()

    def _on_start(self) -> None:
        """Before the thread starts (in the caller's thread)."""

    def _run(self) -> None:
        raise NotImplementedError

    def _after_stop(self) -> None:
        """After the thread ended or the stop timed out."""
