"""Waits that return as soon as what they wait for has come (a poll with a deadline), not after a fixed window."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def until(pred: Callable[[], T], timeout_s: float, poll_s: float = 0.01) -> T:
    """``pred()`` as soon as it is true, or its value at the deadline (falsy: the caller's assertion says what)."""
    deadline = time.monotonic() + timeout_s
    while not (got := pred()) and time.monotonic() < deadline:
        time.sleep(poll_s)
    return got
