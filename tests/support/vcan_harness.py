"""A live SocketCAN vcan interface for the tests: native where the kernel has CAN, a user-mode Linux guest where not.

Routes, tried in order:
1. inside the guest (``TVC_VCAN_CHANNEL`` is set by the guest's init): use that channel;
2. native: AF_CAN works and ``vcan0`` exists or can be created (``modprobe vcan``, ``ip link add``);
3. guest: Debian sid's user-mode-linux (7.2; the bookworm and trixie builds panic on CPUs with a large
   XSAVE area) with sid's libc, fetched with a private apt configuration into
   ``~/.cache/tvc/uml/<versions>/``, its interpreter patched with patchelf. The guest boots with the host
   filesystem as root (hostfs), so it runs the same checkout and virtual environment; its init mounts
   proc, sysfs, /dev/shm and /run, raises ``lo``, inserts the CAN modules and brings up ``vcan0``.
Neither works: the vcan tests are skipped with the reason, except under ``CI=true`` where that fails.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

CHANNEL_ENV = "TVC_VCAN_CHANNEL"
ROUTE_ENV = "TVC_VCAN_ROUTE"
TIMEOUT_ENV = "TVC_UML_TIMEOUT_S"
UNAVAILABLE_ENV = "TVC_VCAN_UNAVAILABLE"  # set to a reason: no route is taken (to test the skip and the CI failure)
HOST_TOOLS = {"patchelf": "patchelf", "insmod": "kmod", "candump": "can-utils", "ip": "iproute2", "dpkg": "dpkg"}
MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)

GUEST_INIT = """#!/bin/sh
# PID 1 of the tvc test guest: set up the CAN stack, run the job, power off. PID 1 must never exit.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
off() { sync; echo o > /proc/sysrq-trigger; sleep 60; }
fail() { echo "guest-init: $*" >&2; echo 126 > "$uml_job/rc"; off; }
mount -t proc proc /proc || fail "mount proc"
mount -t sysfs sysfs /sys || fail "mount sysfs"
mkdir -p /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail "mount /dev/shm"
mount -t tmpfs -o mode=755 tmpfs /run || fail "mount /run"
ip link set lo up || fail "lo up"
for m in MODULES; do insmod "$uml_mods/$m" || fail "insmod $m"; done
ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0 || fail "vcan0"
/bin/sh -c '. "$uml_job/env" && exec /bin/sh "$uml_job/cmd"' </dev/null
echo $? > "$uml_job/rc"
off
""".replace("MODULES", " ".join(MODULES))


@dataclass(frozen=True)
class Route:
    kind: str  # "native", "guest", "unavailable"
    description: str
    channel: str | None = None
    uml: Path | None = None  # prepared guest directory


def _af_can_works() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)  # type: ignore[attr-defined]
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def _native_vcan(channel: str = "vcan0") -> str | None:
    if not _af_can_works():
        return None
    if Path(f"/sys/class/net/{channel}").exists():
        subprocess.run(["ip", "link", "set", "up", channel], capture_output=True)
        return channel
    if os.geteuid() != 0:
        return None
    subprocess.run(["modprobe", "vcan"], capture_output=True)
    r = subprocess.run(["ip", "link", "add", "dev", channel, "type", "vcan"], capture_output=True)
    if r.returncode == 0:
        subprocess.run(["ip", "link", "set", "up", channel], capture_output=True)
        return channel
    return None


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tvc" / "uml"


def _debian_mirror() -> str | None:
    """The Debian archive this machine's apt uses (read from its configuration, never hard-coded)."""
    texts = []
    for p in [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]:
        try:
            texts.append(p.read_text())
        except OSError:
            continue
    for text in texts:
        for m in re.finditer(r"(?:URIs:\s*|deb\s+(?:\[[^\]]*\]\s+)?)(https?://\S+/debian)/?(?:\s|$)", text):
            return m.group(1)
    return None


def _guest_ready(d: Path) -> bool:
    return (d / "bin" / "linux.uml").exists() and (d / "modules").is_dir() and (d / "guest-init.sh").exists()


def _kernel_version(d: Path) -> str:
    return (d / "kernel-version").read_text().strip() if (d / "kernel-version").exists() else "?"


def prepare_guest(log=print) -> Path:
    """A ready guest directory: the newest cached one, or fetch, unpack and patch a new one."""
    root = cache_root()
    cached = sorted((d for d in root.glob("uml-*") if _guest_ready(d)), key=lambda d: d.stat().st_mtime) if root.exists() else []
    if cached and not os.environ.get("TVC_UML_REFRESH"):
        return cached[-1]
    missing = [f"{tool} (Debian package {pkg})" for tool, pkg in HOST_TOOLS.items() if shutil.which(tool) is None]
    if missing:
        raise RuntimeError("the user-mode Linux route needs " + ", ".join(missing) + "; ./test installs them as root")
    mirror = _debian_mirror()
    if mirror is None:
        raise RuntimeError("no Debian archive found in /etc/apt/sources.list*; the guest packages cannot be fetched")
    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fetch-", dir=root))
    try:
        apt = work / "apt"
        for sub in ("lists/partial", "cache/archives/partial"):
            (apt / sub).mkdir(parents=True, exist_ok=True)
        (apt / "sid.sources").write_text(
            f"Types: deb\nURIs: {mirror}\nSuites: sid\nComponents: main\n"
            "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n"
        )
        (apt / "status").write_text("")
        opts = []
        for k, v in (
            ("Dir::Etc::SourceList", apt / "sid.sources"),
            ("Dir::Etc::SourceParts", "/dev/null"),
            ("Dir::State::Lists", apt / "lists"),
            ("Dir::Cache", apt / "cache"),
            ("Dir::State::status", apt / "status"),
            ("APT::Architecture", "amd64"),
            ("APT::Architectures::", "amd64"),
            ("Acquire::Languages", "none"),
            ("APT::Sandbox::User", "root"),
        ):
            opts += ["-o", f"{k}={v}"]
        log("vcan: fetching user-mode-linux and libc6 from Debian sid (private apt configuration)")
        _run(["apt-get", *opts, "-q", "update"], timeout=300)
        debs = work / "debs"
        debs.mkdir()
        _run(["apt-get", *opts, "-q", "download", "user-mode-linux", "libc6"], cwd=debs, timeout=600)
        uml_deb = next(debs.glob("user-mode-linux_*.deb"))
        libc_deb = next(debs.glob("libc6_*.deb"))
        key = f"uml-{uml_deb.name.split('_')[1]}-libc-{libc_deb.name.split('_')[1]}".replace(":", "_")
        dest = root / key
        if _guest_ready(dest):
            return dest
        stage = work / "stage"
        stage.mkdir()
        _run(["dpkg", "-x", str(uml_deb), str(stage / "uml")])
        _run(["dpkg", "-x", str(libc_deb), str(stage / "libc")])
        mods = next((stage / "uml" / "usr" / "lib" / "uml" / "modules").iterdir())
        if dest.exists():
            shutil.rmtree(dest)
        dest.mkdir()
        shutil.move(str(stage / "libc"), dest / "libc")
        shutil.move(str(mods / "kernel"), dest / "modules")
        (dest / "kernel-version").write_text(mods.name + "\n")
        (dest / "bin").mkdir()
        shutil.copy2(stage / "uml" / "usr" / "bin" / "linux.uml", dest / "bin" / "linux.uml")
        libdir = dest / "libc" / "usr" / "lib" / "x86_64-linux-gnu"
        _run(
            [
                "patchelf",
                "--set-interpreter",
                str(libdir / "ld-linux-x86-64.so.2"),
                "--set-rpath",
                str(libdir),
                str(dest / "bin" / "linux.uml"),
            ]
        )
        init = dest / "guest-init.sh"
        init.write_text(GUEST_INIT)
        init.chmod(0o755)
        return dest
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run(cmd: list[str], cwd: Path | None = None, timeout: float = 120) -> None:
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])} … failed ({r.returncode}): {(r.stderr or r.stdout).strip()[-500:]}")


def choose_route(log=print) -> Route:
    forced = os.environ.get(UNAVAILABLE_ENV)
    if forced:  # the harness's own tests: a machine where no route works
        return Route("unavailable", forced)
    inside = os.environ.get(CHANNEL_ENV)
    if inside:
        return Route("native", os.environ.get(ROUTE_ENV, f"native {inside}"), inside)
    if not sys.platform.startswith("linux"):
        return Route("unavailable", f"SocketCAN needs Linux; this is {sys.platform}")
    channel = _native_vcan()
    if channel:
        return Route("native", f"native SocketCAN on {channel} (kernel {os.uname().release})", channel)
    if os.uname().machine != "x86_64":
        return Route(
            "unavailable", f"no CAN in this kernel and the user-mode Linux route is for x86_64, not {os.uname().machine}"
        )
    try:
        guest = prepare_guest(log)
    except (RuntimeError, OSError, subprocess.SubprocessError, StopIteration) as exc:
        return Route(
            "unavailable",
            f"no CAN in this kernel (AF_CAN fails) and the user-mode Linux guest cannot be "
            f"prepared: {exc}. Run as root on Linux with Debian's package archive reachable, or "
            f"on a kernel with vcan (modprobe vcan).",
        )
    return Route("guest", f"user-mode Linux guest, kernel {_kernel_version(guest)} ({guest.name})", None, guest)


@dataclass(frozen=True)
class GuestResult:
    returncode: int
    output: str
    seconds: float
    timed_out: bool


def run_in_guest(guest: Path, command: list[str], cwd: Path, env: dict[str, str], timeout_s: float) -> GuestResult:
    """Boot the guest, run ``command`` in ``cwd`` with ``env``, return its exit status and console output."""
    job = Path(tempfile.mkdtemp(prefix="tvc-uml-job-", dir="/tmp"))
    try:
        exports = "".join(f"export {k}={_sh_quote(v)}\n" for k, v in env.items())
        (job / "env").write_text(exports + f"cd {_sh_quote(str(cwd))}\n")
        (job / "cmd").write_text(" ".join(_sh_quote(c) for c in command) + " 2>&1\n")
        (job / "umldir").mkdir()
        args = [
            str(guest / "bin" / "linux.uml"),
            "mem=2G",
            "seccomp=on",
            "root=/dev/root",
            "rootfstype=hostfs",
            "rootflags=/",
            "rw",
            f"init={guest / 'guest-init.sh'}",
            "con=null",
            "con0=null,fd:1",
            "loglevel=2",
            f"uml_dir={job / 'umldir'}",
            "umid=tvc",
            f"uml_job={job}",
            f"uml_mods={guest / 'modules'}",
        ]
        t0 = time.monotonic()
        p = subprocess.Popen(
            args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={"PATH": "/usr/bin:/bin", "TMPDIR": "/dev/shm"},
            start_new_session=True,
        )
        timed_out = False
        try:
            out, _ = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            _kill_group(p)
            out, _ = p.communicate()
        seconds = time.monotonic() - t0
        text = out.decode(errors="replace").replace("\r\n", "\n")
        rc_file = job / "rc"
        rc = int(rc_file.read_text().strip()) if rc_file.exists() else -1
        return GuestResult(rc, text, seconds, timed_out)
    finally:
        shutil.rmtree(job, ignore_errors=True)


def _kill_group(p: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return
        try:
            p.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _sh_quote(s: str) -> str:
    return "'" + s.replace("'", "'\"'\"'") + "'"
