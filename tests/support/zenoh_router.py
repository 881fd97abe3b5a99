"""A plain Zenoh router process on loopback (no roles, no TLS) and a client session to it.

pip's eclipse-zenoh has no zenohd: the router is a Python router session in its own process, multicast
scouting off, listening on ``tcp/127.0.0.1:PORT``. The roles router with certificates is ``zenoh_tls.Router``.
"""

from __future__ import annotations

import subprocess
import sys

import zenoh

from tests.support.zenoh_tls import free_tcp_port

__all__ = ["client_session", "free_tcp_port", "start_router"]

ROUTER = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%s"]' % sys.argv[1])
s = zenoh.open(c)
print("ready", flush=True)
while True:
    time.sleep(1)
"""


def start_router(port: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", ROUTER, str(port)], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def client_session(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    return zenoh.open(c)
