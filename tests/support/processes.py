"""`tvc` commands as separate processes, the way the vcan tests run them."""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

# Scheduling priority (nice) by command, where the tests may raise it (root, as in the vcan guest). On a vehicle
# the actuators' firmware runs on its own microcontrollers and the driver on a computer whose other work it
# outranks; in the guest all of them, and the test's own tools (CLI starts of several seconds, candump, the
# autopilot stand-in), share one CPU. The simulator stands for that separate hardware, so it comes first, the
# driver second and the tools last: otherwise a slow host starves the "actuators" for seconds (docs/testing.md).
PRIORITY = {"sim": -10, "run": -5}


def tvc_argv(cmd: list[str]) -> list[str]:
    """The argv of ``tvc CMD...``, under ``nice`` at the command's priority when this process may raise it."""
    argv = [sys.executable, "-m", "tvc", *cmd]
    nice = PRIORITY.get(cmd[0]) if cmd else None
    if nice is not None and os.geteuid() == 0:
        argv = ["nice", "-n", str(nice), *argv]  # nice execs the command: the pid stays the tvc process's
    return argv


def start_tvc(cmd: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """A tvc process whose log goes to a file (a pipe nobody reads would fill up and block it)."""
    with log.open("w") as f:
        return subprocess.Popen(tvc_argv(cmd), stderr=f, env=env)


def wait_for_line(path: Path, word: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and word in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{word!r} not in {path}:\n{path.read_text()[-3000:] if path.exists() else '(no file)'}")


def stop_all(*procs: subprocess.Popen | None, kill: bool = False) -> None:
    """Terminate (or kill) every process still running, then reap each one (None: never started)."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill() if kill else p.terminate()
        if p is not None:
            p.wait(10)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port free on 127.0.0.1 for ``kind`` (UDP by default) now; the kernel may give it away again."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
