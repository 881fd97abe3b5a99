"""`tvc` commands as separate processes, the way the vcan tests run them."""

import subprocess
import sys
import time
from pathlib import Path


def start_tvc(cmd: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """A tvc process whose log goes to a file (a pipe nobody reads would fill up and block it)."""
    with log.open("w") as f:
        return subprocess.Popen([sys.executable, "-m", "tvc", *cmd], stderr=f, env=env)


def wait_for_line(path: Path, word: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and word in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{word!r} not in {path}:\n{path.read_text()[-3000:] if path.exists() else '(no file)'}")
