"""The host-idle benchmark's measurement: only the prepared call is timed, for each sleep before it."""

from __future__ import annotations

import time

from tests.bench.host_idle import SLEEPS_S, measure


def _burn(cpu_s: float) -> None:
    end = time.thread_time() + cpu_s
    while time.thread_time() < end:
        pass


def test_the_prepare_and_the_sleep_are_left_out_of_the_calls_cpu():
    def prepare():
        _burn(0.004)  # the input's making: 20 times the call's CPU, untimed

        def call():
            _burn(0.0002)

        return call

    got = measure(prepare, 5)
    assert set(got) == set(SLEEPS_S)
    for name, us in got.items():
        assert 200.0 <= us < 2000.0, (name, got)  # the call's 0.2 ms, never the prepare's 4 ms nor a sleep's 4.5 ms
