"""The one thread shape of the adapters: a daemon thread that runs ``_run`` until ``stop`` is asked.

``stop`` sets the stop event, waits for the thread at most ``stop_timeout_s`` (a thread stuck in a
library call must not hold up the service's exit) and then calls ``_after_stop``. ``_run`` loops on
``self._stop`` (``is_set`` or ``wait``); a subclass that needs set-up before the thread starts overrides
``_on_start``.

Every worker reports its health (``health()``): whether its thread is alive, the last error (an exception
that escaped ``_run``, or one the loop caught and passed to ``_note_error``) and the monotonic time of its
last progress, which ``_run`` marks with ``_beat()`` once per cycle.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Self


@dataclass(frozen=True, slots=True)
class WorkerHealth:
    """One adapter thread's health, as the service's supervisor reads it."""

    name: str
    alive: bool
    error: str | None
    progress_ns: int | None
    errors: int


class Worker:
    thread_name = "worker"
    stop_timeout_s = 2.0

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: str | None = None
        self._errors = 0
        self._progress_ns: int | None = None

    def start(self) -> Self:
        self._on_start()
        self._progress_ns = time.monotonic_ns()
        self._thread = threading.Thread(target=self._main, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float | None = None) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.stop_timeout_s if timeout_s is None else timeout_s)
        self._after_stop()

    def health(self) -> WorkerHealth:
        """Alive, last error and last progress (a snapshot; safe from any thread)."""
        thread = self._thread
        return WorkerHealth(
            name=self.thread_name,
            alive=thread is not None and thread.is_alive(),
            error=self._error,
            progress_ns=self._progress_ns,
            errors=self._errors,
        )

    def _beat(self) -> None:
        """Mark progress: ``_run`` calls it once per cycle."""
        self._progress_ns = time.monotonic_ns()

    def _note_error(self, exc: BaseException) -> None:
        """Keep an error the loop caught and survived (the last one, and a count)."""
        self._error = f"{type(exc).__name__}: {exc}"
        self._errors += 1

    def _main(self) -> None:
        try:
            self._run()
        except BaseException as exc:
            self._note_error(exc)
            raise

    def _on_start(self) -> None:
        """Before the thread starts (in the caller's thread)."""

    def _run(self) -> None:
        raise NotImplementedError

    def _after_stop(self) -> None:
        """After the thread ended or the stop timed out."""
