"""The project's MAVLink fuzz (tests/integration/test_fuzz_mavlink.py's ``Fuzz``) as a flood at full speed, from a
process of its own (as an autopilot or an attacker would be: it does not share the service's interpreter).

``python -m tests.support.mavlink_flood PORT SECONDS SEED CLIENTS PARAM,NAMES`` builds a pool of seeded fuzz
datagrams, prints ``ready``, sends the pool round and round from ``CLIENTS`` sockets without pause for ``SECONDS``
and prints ``{"sent": N, "seconds": S}``. ``Flood`` runs it from a test or a benchmark.
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time

POOL = 4000


class Flood:
    """The flood process: ``start`` returns once the pool is built; ``result`` waits for the end."""

    def __init__(self, port: int, seconds: float, seed: int, clients: int, param_names: list[str], nice: int = 0) -> None:
        self.cmd = [sys.executable, "-m", __name__, str(port), str(seconds), str(seed), str(clients), ",".join(param_names)]
        self.cmd += [str(nice)] if nice else []
        self.proc: subprocess.Popen[str] | None = None
        self.started_s = 0.0

    def start(self) -> Flood:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        assert line.strip() == "ready", line
        self.started_s = time.monotonic()
        return self

    def result(self, timeout_s: float = 60.0) -> dict:
        assert self.proc is not None and self.proc.stdout is not None
        out = self.proc.stdout.read()
        self.proc.wait(timeout_s)
        return json.loads(out)

    def kill(self) -> None:
        """End the process if it still runs, and close its pipe."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def main() -> None:
    from tests.integration import test_fuzz_mavlink as fz

    port, seconds, seed, clients = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    if len(sys.argv) > 6:
        os.nice(int(sys.argv[6]))
    fz.PARAM_NAMES[:] = sys.argv[5].split(",")
    fuzz = fz.Fuzz(random.Random(seed))
    pool = [fuzz.datagram()[1] for _ in range(POOL)]
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(clients)]
    for s in socks:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # what the device sends back is not read
    dest = ("127.0.0.1", port)
    print("ready", flush=True)
    sent = 0
    t0 = time.monotonic()
    end = t0 + seconds
    while time.monotonic() < end:
        for i, data in enumerate(pool[sent % POOL : sent % POOL + 200]):
            try:
                socks[i % clients].sendto(data, dest)
            except OSError:
                pass
        sent += min(200, POOL - sent % POOL)
    print(json.dumps({"sent": sent, "seconds": time.monotonic() - t0}), flush=True)


if __name__ == "__main__":
    main()
