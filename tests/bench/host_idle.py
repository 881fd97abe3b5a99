"""What this host charges a thread for the same work after it slept: the same code, back to back and after a sleep.

`python3 -m tests.bench.run --service-cpu` runs it beside the running service's figures (tests/bench/service_cpu.py).
The service's loop sleeps most of each period (about 4.5 ms of 5 at 200 Hz) and then works a few hundred µs. A
fixed pure-Python kernel (float arithmetic on a few locals: no memory to speak of) and ``Driver.step`` itself on the
paper's circle in virtual time (the rig of the tests, the simulator closing the loop untimed) are timed in thread CPU
time, back to back and after sleeping what the loop sleeps at 200 Hz and at 1 kHz, in alternating blocks. Their
ratio is the host's, not the code's: a burst after an idle sleep runs slower on this virtual machine as a whole (the
kernel's tight loop slows as much as ``Driver.step``, so it is not the caches), and the thread's CPU clock counts it.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

Prepared = Callable[[], Callable[[], object]]  # builds one call's input (untimed), returns the call to time

SLEEPS_S = {"back_to_back": 0.0, "after_4_5_ms": 0.0045, "after_0_6_ms": 0.0006}  # the loop's idle at 200 Hz, 1 kHz
BLOCKS = 4  # alternating blocks of each sleep, so that the host's drift falls on all of them alike


def kernel() -> float:
    """About 150 µs of interpreted float arithmetic on this machine, back to back."""
    s = 0.0
    for i in range(3000):
        s += i * 0.5
    return s


def _kernel() -> Callable[[], object]:
    return kernel


def driver_step() -> Prepared:
    """``Driver.step`` on the paper's circle (setpoints at 50 Hz) after 2 s of flight, the tracking tick: each prepare
    delivers the last step's frames, advances the simulator a period and builds the step's input, as the service's
    receive does; the call is the step alone."""
    from firmware_sim.sim import Frame
    from tests.support.rig import Rig
    from tvc.control.driver import StepInput
    from tvc.control.setpoint import Setpoint, SetpointMode
    from tvc.tools.virtual_time import rx_frames

    rig = Rig().active()
    loop = rig.loop

    def setpoint() -> Setpoint | None:
        t_ns = loop.now_ns
        if t_ns // loop.period_ns % 4:
            return rig.mailbox.latest()
        t = t_ns / 1e9
        sp = Setpoint(SetpointMode.ANGLE, t_ns, "bench", math.pi / 9 * math.sin(t), math.pi / 9 * math.cos(t))
        rig.mailbox.put(sp)
        return sp

    for _ in range(400):
        rig.tick(setpoint())
    sent: list[tuple[int, bytes]] = []

    def prepare() -> Callable[[], object]:
        for aid, data in sent:
            loop.sim.receive(Frame(aid, data))
        loop.now_ns += loop.period_ns
        inp = StepInput(loop.now_ns, loop.period_ns, rx_frames(loop.sim.advance(loop.now_ns), loop.now_ns), setpoint())

        def call() -> object:
            sent[:] = loop.driver.step(inp).frames
            return None

        return call

    return prepare


def _times_us(prepare: Prepared, sleep_s: float, n: int) -> list[float]:
    out = []
    for _ in range(n):
        call = prepare()
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.thread_time_ns()
        call()
        out.append((time.thread_time_ns() - t0) / 1e3)
    return out


def measure(prepare: Prepared, n: int) -> dict[str, float]:
    """The median thread CPU (µs) of the prepared call for each sleep before it, over ``BLOCKS`` alternating blocks of
    ``n``."""
    got: dict[str, list[float]] = {k: [] for k in SLEEPS_S}
    for _ in range(BLOCKS):
        for name, sleep_s in SLEEPS_S.items():
            got[name] += _times_us(prepare, sleep_s, n)
    return {name: round(statistics.median(v), 1) for name, v in got.items()}


def host_idle(quick: bool = False) -> dict:
    """The kernel's and ``Driver.step``'s CPU back to back and after the loop's sleeps, and their ratios."""
    n = 60 if quick else 200
    k, s = measure(_kernel, n), measure(driver_step(), n)

    def ratios(after: str) -> dict[str, float]:
        return {"kernel": round(k[after] / k["back_to_back"], 2), "driver_step": round(s[after] / s["back_to_back"], 2)}

    return {
        "kernel_us": k,
        "driver_step_us": s,
        "factor_200hz": ratios("after_4_5_ms"),
        "factor_1khz": ratios("after_0_6_ms"),
        "conditions": f"thread CPU time, medians of {BLOCKS} alternating blocks of {n} calls for each sleep before the "
        "call (none; 4.5 ms, what the loop sleeps at 200 Hz; 0.6 ms, at 1 kHz); the kernel is fixed float arithmetic, "
        "driver_step the tree's Driver.step on the paper's circle in virtual time (setpoints at 50 Hz, monitor off), its "
        "input built before the sleep",
    }
