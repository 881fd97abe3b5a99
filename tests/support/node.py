"""The Node checks of tests/js/: Foxglove's own libraries, pinned by tests/js/package-lock.json.

``npm ci`` installs them once into ``~/.cache/tvc/node/<hash of the lockfile>/node_modules`` (outside the
repository; a changed lockfile gets a new directory), and the scripts find them through
``TVC_NODE_MODULES``. When node or npm is missing, or the install fails, ``NodeChecks.unavailable`` says why.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.support import ROOT

JS = ROOT / "tests" / "js"
UNAVAILABLE_ENV = "TVC_NODE_UNAVAILABLE"  # set to a reason: behave as if node were missing (to test the skip)
MIN_NODE_MAJOR = 18


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    digest = hashlib.sha256((JS / "package-lock.json").read_bytes()).hexdigest()[:16]
    return Path(base) / "tvc" / "node" / digest


@dataclass
class NodeChecks:
    node: str | None
    modules: Path | None
    unavailable: str | None = None
    installed_s: float = 0.0

    def run(self, script: str, *args: str, stdin: str | None = None, timeout_s: float = 120.0) -> dict[str, Any]:
        """Run tests/js/SCRIPT and return its one JSON line; a non-zero exit raises with its stderr."""
        assert self.node and self.modules, self.unavailable
        env = {**os.environ, "TVC_NODE_MODULES": str(self.modules)}
        res = subprocess.run(
            [self.node, str(JS / script), *args], input=stdin, capture_output=True, text=True, timeout=timeout_s, env=env
        )
        if res.returncode != 0:
            raise AssertionError(f"node {script} exited {res.returncode}:\n{res.stderr[-4000:]}")
        return json.loads(res.stdout.strip().splitlines()[-1])

    def popen(self, script: str, *args: str) -> subprocess.Popen:
        assert self.node and self.modules, self.unavailable
        env = {**os.environ, "TVC_NODE_MODULES": str(self.modules)}
        return subprocess.Popen(
            [self.node, str(JS / script), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )


def install() -> NodeChecks:
    import time

    if reason := os.environ.get(UNAVAILABLE_ENV):
        return NodeChecks(None, None, reason)
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        missing = " and ".join(n for n, p in (("node", node), ("npm", npm)) if not p)
        return NodeChecks(None, None, f"{missing} not on PATH: the Foxglove checks need Node.js >= {MIN_NODE_MAJOR} and npm")
    version = subprocess.run([node, "--version"], capture_output=True, text=True).stdout.strip()
    try:
        major = int(version.lstrip("v").split(".")[0])
    except ValueError:
        major = 0
    if major < MIN_NODE_MAJOR:
        return NodeChecks(None, None, f"node {version or '?'} is older than {MIN_NODE_MAJOR}")
    target = cache_dir()
    modules = target / "node_modules"
    stamp = target / ".installed"
    target.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with (target / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # two test runs at once install once
        if not stamp.exists():
            for name in ("package.json", "package-lock.json"):
                shutil.copyfile(JS / name, target / name)
            res = subprocess.run(
                [npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts", "--loglevel=error"],
                cwd=target,
                capture_output=True,
                text=True,
                timeout=600,
            )
            if res.returncode != 0:
                return NodeChecks(None, None, f"npm ci in {target} failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
            stamp.write_text(version + "\n")
    return NodeChecks(node, modules, installed_s=time.monotonic() - t0)
