"""A Zenoh router process with the project's roles configuration, its certificates, and role clients.

The certificates come from ``config/zenoh-certs.sh`` (made once per test session in a temporary
directory); the router runs ``config/zenoh-router-roles.json5`` with the certificate paths pointed there,
on a free loopback port, in its own process.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import zenoh

from tests.support import ROOT

ROUTER = """
import sys, time, zenoh
conf = zenoh.Config.from_file(sys.argv[1])
s = zenoh.open(conf)
print("ready", flush=True)
while True:
    time.sleep(1)
"""


def free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def make_certs(out: Path) -> Path:
    subprocess.run(["bash", str(ROOT / "config" / "zenoh-certs.sh"), str(out)], check=True, capture_output=True)
    return out


def configured(name: str, certs: Path, port: int, dest: Path) -> Path:
    """A copy of ``config/NAME`` with the certificate paths (and the driver's credential) in ``certs`` and the
    endpoint on ``port``."""
    text = (ROOT / "config" / name).read_text().replace("/etc/tvc/zenoh", str(certs))
    text = text.replace("/run/credentials/tvc.service/zenoh-", f"{certs}/")
    path = dest / name
    path.write_text(text.replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    return path


class Router:
    """The roles router in its own process (a Python router session: pip's eclipse-zenoh has no zenohd)."""

    def __init__(self, certs: Path, dest: Path, port: int | None = None) -> None:
        self.port = port or free_tcp_port()
        self.config_file = configured("zenoh-router-roles.json5", certs, self.port, dest)
        self.proc = subprocess.Popen([sys.executable, "-c", ROUTER, str(self.config_file)], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        assert self.proc.stdout is not None
        self.proc.stdout.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def client_config(port: int, tls: dict[str, object] | None, scheme: str = "tls", timeout_ms: int = 2000) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([f"{scheme}/127.0.0.1:{port}"]))
    c.insert_json5("connect/timeout_ms", str(timeout_ms))
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


def role_tls(certs: Path, role: str, ca: str = "ca") -> dict[str, object]:
    """The TLS block of a client holding ``role``'s certificate (``ca``: the CA it trusts for the router)."""
    return {
        "root_ca_certificate": str(certs / f"{ca}.pem"),
        "connect_private_key": str(certs / f"{role}.key"),
        "connect_certificate": str(certs / f"{role}.pem"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def role_session(certs: Path, port: int, role: str) -> zenoh.Session:
    return zenoh.open(client_config(port, role_tls(certs, role)))
