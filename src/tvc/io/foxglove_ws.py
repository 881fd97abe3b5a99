"""Adapter: the live view, the telemetry channels served over the Foxglove WebSocket protocol.

The official ``foxglove-sdk`` serves the recording's channels, with the same topics, schema names and
JSON schemas (from ``TOPICS``), to Foxglove or Lichtblick connected to ``ws://HOST:PORT`` (subprotocol
``foxglove.sdk.v1``). The server runs in a child process (``python -m tvc.io.foxglove_ws``): its
WebSocket threads and the Python calls that feed them stay out of the control loop's process, where a
client's every message cost the loop's timing (measured: tests/bench/run.py --live). In the service,
``FoxgloveServer`` is a telemetry consumer: its thread takes items from the hub's bounded queue and
writes them, one line each, to the child's stdin without ever blocking; the child reports its counters
on stdout every ``REPORT_S`` (its progress, for the supervisor).

Bounded everywhere: the hub queue drops its oldest item (``dropped``); a full pipe drops the newest
(``pipe_dropped``); the SDK keeps at most ``backlog`` messages per client and drops the oldest for that
client only (``outbox_full``: the SDK's reports of that, counted). The child runs at a lower CPU priority
(``CHILD_NICE``): a client that makes it work hard (one that never reads makes the SDK drop and warn for
every message) takes CPU from the live view, not from the control loop.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import select
import subprocess
import sys
import threading
import time
from typing import Any

from tvc.config import host_port
from tvc.errors import TvcError
from tvc.io.counts import FoxgloveCounts
from tvc.io.log import EventLog
from tvc.io.telemetry import TOPICS, BoundedQueue, channel_topic
from tvc.io.worker import Worker, WorkerHealth

SUBPROTOCOL = "foxglove.sdk.v1"
PIPE_BYTES = 1 << 20  # the pipe to the child, and at most this much more waiting in this process
CHILD_NICE = 10  # the live view is best effort: its process yields the CPU to the control loop's
REPORT_S = 0.2  # the child's counters line: its sign of life, well inside the supervisor's wedge bound
_DROPPED_SINCE = re.compile(r"(\d+) dropped since last warning")


class FoxgloveServer(Worker):
    """The service side: the child process, fed from the hub queue."""

    thread_name = "foxglove"
    stop_timeout_s = 5.0

    def __init__(
        self,
        address: str,
        queue: BoundedQueue,
        log: EventLog,
        topics: tuple[str, ...] = tuple(TOPICS),
        backlog: int = 256,
        start_timeout_s: float = 10.0,
    ) -> None:
        super().__init__()
        self.host, self.requested_port = host_port(address, "telemetry.foxglove")
        self.queue = queue
        self.log = log
        self.topics = topics
        self.backlog = backlog
        self.start_timeout_s = start_timeout_s
        self.port: int | None = None
        self.sent = 0
        self.pipe_dropped = 0
        self.child: dict[str, Any] = {}
        self.exited: int | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._pending = bytearray()
        self._stdout = b""
        self._heard_ns: int | None = None  # when the child last reported its counters (every ``REPORT_S``)

    def _on_start(self) -> None:
        cmd = [sys.executable, "-m", "tvc.io.foxglove_ws", "--host", self.host, "--port", str(self.requested_port)]
        cmd += ["--backlog", str(self.backlog), "--topics", ",".join(self.topics), "--nice", str(CHILD_NICE)]
        self._proc = proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert proc.stdin is not None and proc.stdout is not None
        try:
            import fcntl

            fcntl.fcntl(proc.stdin.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, AttributeError, OSError):
            pass  # the default pipe size: fewer messages in flight, the same bounds
        os.set_blocking(proc.stdin.fileno(), False)
        answered = select.select([proc.stdout], [], [], self.start_timeout_s)[0]
        first = proc.stdout.readline() if answered else b""  # {"port": N}, {"error": ...}, or EOF when it failed
        try:
            self.child = json.loads(first)
            self.port = int(self.child["port"])
        except (ValueError, KeyError, TypeError):
            proc.kill()
            proc.wait()
            proc.stdout.close()
            proc.stdin.close()
            why = self.child.get("error") if isinstance(self.child, dict) else None
            why = why or (f"no answer within {self.start_timeout_s:g} s" if not answered else None)
            raise TvcError(
                f"the live view did not start on {self.host}:{self.requested_port}: {why or f'exit {proc.returncode}'}"
            ) from None
        os.set_blocking(proc.stdout.fileno(), False)
        self._heard_ns = time.monotonic_ns()
        self.log.event("foxglove_server", url=f"ws://{self.host}:{self.port}", subprotocol=SUBPROTOCOL, topics=len(self.topics))

    def _run(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdin is not None
        fd = proc.stdin.fileno()
        while not self._stop.is_set():
            self._beat()
            for item in self.queue.get_all(timeout_s=0.1):
                if self.exited is not None or len(self._pending) >= PIPE_BYTES:
                    self.pipe_dropped += 1
                    continue
                self._pending += b"%s %d " % (item.topic.encode(), item.wall_ns) + item.json() + b"\n"
                self.sent += 1
            if self._pending and self.exited is None:
                try:
                    del self._pending[: os.write(fd, self._pending)]
                except BlockingIOError:
                    pass  # the pipe is full: the rest waits, bounded by PIPE_BYTES
                except OSError as exc:  # the child is gone
                    self._child_exited(str(exc))
            self._read_counters()

    def _read_counters(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        try:
            chunk = self._proc.stdout.read()
        except OSError:
            chunk = None
        if chunk:
            self._heard_ns = time.monotonic_ns()
            self._stdout += chunk
            *lines, self._stdout = self._stdout.split(b"\n")
            for line in lines[-1:]:
                try:
                    self.child = json.loads(line)
                except ValueError:
                    pass
        if self.exited is None and self._proc.poll() is not None:
            self._child_exited(f"exit status {self._proc.returncode}")

    def health(self) -> WorkerHealth:
        """The feeding thread's and the server process's: dead when either ended; its progress the older of the
        thread's last cycle and the process's last report (a stopped or hung child reports nothing)."""
        h = super().health()
        alive = h.alive and self.exited is None
        error = h.error if self.exited is None else f"the server process exited ({self.exited})"
        progress = h.progress_ns if h.progress_ns is None or self._heard_ns is None else min(h.progress_ns, self._heard_ns)
        return WorkerHealth(h.name, alive, error, progress, h.errors)

    def _child_exited(self, why: str) -> None:
        assert self._proc is not None
        self.exited = self._proc.poll() if self._proc.poll() is not None else -1
        self._note_error(RuntimeError(why))
        self._pending.clear()
        self.log.event("foxglove_server_exited", level="error", detail=why)

    def _after_stop(self) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()  # EOF: the child stops its server and exits
        except OSError:
            pass
        try:
            proc.wait(3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

    @property
    def pid(self) -> int | None:
        """The server process."""
        return self._proc.pid if self._proc is not None else None

    def snapshot(self) -> FoxgloveCounts:
        c = self.child
        return FoxgloveCounts(
            port=self.port or 0,
            sent=self.sent,
            dropped=self.queue.dropped,
            pipe_dropped=self.pipe_dropped,
            pending_bytes=len(self._pending),
            logged=c.get("logged", 0),
            errors=c.get("errors", 0),
            clients=c.get("clients", 0),
            subscriptions=c.get("subscriptions", 0),
            outbox_full=c.get("outbox_full", 0),
            outbox_dropped_reported=c.get("outbox_dropped_reported", 0),
            running=self.exited is None,
        )


# ---------------------------------------------------------------------------------------------- the child


class _Counters:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.logged = 0
        self.errors = 0
        self.outbox_full = 0
        self.outbox_dropped_reported = 0
        self.subscriptions: dict[int, set[str]] = {}

    def line(self, port: int) -> bytes:
        with self.lock:
            return (
                json.dumps(
                    {
                        "port": port,
                        "logged": self.logged,
                        "errors": self.errors,
                        "clients": len(self.subscriptions),
                        "subscriptions": sum(len(t) for t in self.subscriptions.values()),
                        "outbox_full": self.outbox_full,
                        "outbox_dropped_reported": self.outbox_dropped_reported,
                    }
                ).encode()
                + b"\n"
            )


class _SdkLog(logging.Handler):
    """The SDK logs through Python's ``logging`` (logger ``foxglove``): its warnings go to the event log, and
    each report of a client's full outbox (messages dropped for that client) is counted."""

    def __init__(self, counters: _Counters, log: EventLog) -> None:
        super().__init__(logging.INFO)
        self.counters = counters
        self.log = log

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "outbox" in text and "full" in text:
            with self.counters.lock:
                self.counters.outbox_full += 1
                m = _DROPPED_SINCE.search(text)
                self.counters.outbox_dropped_reported += int(m.group(1)) if m else 0
            self.log.limited("foxglove_client_slow", "foxglove_client_slow", detail=text)
        elif record.levelno >= logging.WARNING:
            self.log.limited(f"foxglove_sdk_{record.levelname.lower()}", "foxglove_sdk", level="warning", detail=text)


def serve(host: str, port: int, backlog: int, topics: tuple[str, ...]) -> int:
    """The child: a foxglove-sdk server fed by lines ``TOPIC WALL_NS JSON`` on stdin until EOF."""
    import foxglove
    from foxglove.websocket import ChannelView, Client, ServerListener

    log = EventLog("tvc.foxglove", sys.stderr)
    counters = _Counters()
    sdk_logger = logging.getLogger("foxglove")
    sdk_logger.addHandler(_SdkLog(counters, log))
    sdk_logger.propagate = False  # into the event log only, never Python's root logger
    sdk_logger.setLevel(logging.INFO)  # the full-outbox reports are INFO

    class Listener(ServerListener):
        def on_subscribe(self, client: Client, channel: ChannelView) -> None:
            with counters.lock:
                counters.subscriptions.setdefault(client.id, set()).add(channel.topic)

        def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
            with counters.lock:
                subscribed = counters.subscriptions.get(client.id, set())
                subscribed.discard(channel.topic)
                if not subscribed:
                    counters.subscriptions.pop(client.id, None)

    context = foxglove.Context()
    channels = {
        topic.encode(): foxglove.Channel(
            channel_topic(topic),
            schema=foxglove.Schema(name=TOPICS[topic][0], encoding="jsonschema", data=json.dumps(TOPICS[topic][1]).encode()),
            message_encoding="json",
            context=context,
        )
        for topic in topics
    }
    out = sys.stdout.buffer
    try:
        server = foxglove.start_server(
            name="tvc", host=host, port=port, context=context, server_listener=Listener(), message_backlog_size=backlog
        )
    except RuntimeError as exc:  # FoxgloveError: the address is taken or not this machine's
        out.write(json.dumps({"error": str(exc)}).encode() + b"\n")
        out.flush()
        return 1
    out.write(counters.line(server.port))
    out.flush()
    done = threading.Event()

    def report() -> None:
        while not done.wait(REPORT_S):
            try:
                out.write(counters.line(server.port))
                out.flush()
            except OSError:
                return

    threading.Thread(target=report, name="report", daemon=True).start()
    try:
        for line in sys.stdin.buffer:
            try:
                topic, stamp, payload = line.rstrip(b"\n").split(b" ", 2)
                channel, log_time = channels[topic], int(stamp)
            except (ValueError, KeyError):  # not a line of FoxgloveServer's: counted, skipped
                with counters.lock:
                    counters.errors += 1
                log.limited("foxglove_bad_line", "foxglove_bad_line", level="warning", line=line[:80].decode(errors="replace"))
                continue
            try:
                channel.log(payload, log_time=log_time)
                with counters.lock:
                    counters.logged += 1
            except Exception as exc:  # the SDK raises its own errors; the live view goes on
                with counters.lock:
                    counters.errors += 1
                log.limited("foxglove_log_failed", "foxglove_log_failed", error=str(exc))
    finally:
        done.set()
        server.stop()
        del channels, context
        time.sleep(0.05)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tvc.io.foxglove_ws", description="the live view's server process")
    ap.add_argument("--host", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--backlog", type=int, default=256)
    ap.add_argument("--topics", default=",".join(TOPICS))
    ap.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by this much first")
    args = ap.parse_args(argv)
    if args.nice > 0:
        os.nice(args.nice)
    return serve(args.host, args.port, args.backlog, tuple(t for t in args.topics.split(",") if t))


if __name__ == "__main__":
    sys.exit(main())
