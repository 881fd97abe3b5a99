"""Adapter: telemetry on Eclipse Zenoh, in its own thread behind a bounded queue.

Keys below ``telemetry.key_prefix`` (default ``auv/tvc``): ``state`` (the sampled status, JSON),
``events`` (state changes and faults as they happen), ``setpoints`` (as received), ``legs``, ``loads`` (the load
monitor's estimates, 50 Hz), ``tf``, ``log``,
``scene`` (the same messages and schemas as the recording, ``tvc.io.telemetry.TOPICS``), and ``counters``
(rejected inputs, 1 Hz, ``tvc.Counters``). A liveliness token ``alive`` while the service runs; the
queryables ``query/state``, ``query/config`` and ``query/schemas`` (the schema version, and every key's
schema name and schema), each answering on its own key; with ``telemetry.zenoh_commands``, the queryables
``cmd/estop`` and ``cmd/clear`` (a get is the request, the reply its acknowledgement). A command acts only
on a get whose key expression is exactly its key and whose payload is its name (``b"estop"``,
``b"clear"``); anything else (a wildcard such as ``auv/tvc/**`` or ``auv/tvc/cmd/*``, a wrong or missing
payload) never acts and gets an error reply ``{"command", "accepted": false, "reason"}``, counted by reason.
Who may send commands at all is the router's access control (config/zenoh-router-roles.json5). Multicast
scouting is always off; endpoints come from the configuration (loopback by default). When the session
cannot open (a client whose router is down) the thread retries every second; a router that dies and
returns is reconnected by Zenoh itself. The control loop never waits: the queue drops its oldest item
when Zenoh is slow.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from msgspec.structs import replace

from tvc.config import TelemetryConfig
from tvc.control.status import Counts
from tvc.errors import ZenohUnreachable
from tvc.io.counts import Rejected, ServiceStatus, ZenohCounts
from tvc.io.log import EventLog
from tvc.io.records import to_json
from tvc.io.telemetry import COUNTERS_SCHEMA, SCHEMA_VERSION, TOPICS, BoundedQueue
from tvc.io.worker import Worker, WorkerHealth

PUBLISHED = ("state", "events", "setpoints", "legs", "loads", "tf", "log", "scene")


def session_config(tel: TelemetryConfig, connect: tuple[str, ...] | None = None) -> zenoh.Config:
    """A Zenoh configuration with multicast scouting off and only the configured endpoints."""
    conf = zenoh.Config.from_file(tel.zenoh_config_file) if tel.zenoh_config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(tel.zenoh_mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if tel.zenoh_mode == "client" else "true")
    endpoints = list(connect if connect is not None else tel.zenoh_connect)
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    if tel.zenoh_mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(list(tel.zenoh_listen)))
    if tel.zenoh_mode == "client":
        conf.insert_json5("connect/timeout_ms", "0")  # fail at once when no router answers: the thread retries
    conf.insert_json5("connect/retry", "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2}")
    return conf


def query(tel: TelemetryConfig, connect: tuple[str, ...], key: str, timeout_s: float, payload: bytes | None = None) -> list[str]:
    """One query as a client of ``connect``: the payloads of its replies, good or error. Raises ``ZenohUnreachable``."""
    try:
        with zenoh.open(session_config(replace(tel, zenoh_mode="client"), connect)) as session:
            replies = [r.ok or r.err for r in session.get(key, payload=payload, timeout=timeout_s)]
            return [r.payload.to_string() for r in replies if r is not None]
    except zenoh.ZError as exc:
        raise ZenohUnreachable(f"cannot reach {', '.join(connect)}: {exc}") from exc


class ZenohPublisher(Worker):
    thread_name = "zenoh"
    stop_timeout_s = 5.0

    def __init__(
        self,
        tel: TelemetryConfig,
        queue: BoundedQueue,
        status: Callable[[], ServiceStatus | None],
        config_dict: Callable[[], dict[str, Any]],
        counters: Callable[[], Rejected | None],
        log: EventLog,
        connect: tuple[str, ...] | None = None,
        commands: dict[str, Callable[[], None]] | None = None,
    ) -> None:
        super().__init__()
        self.tel = tel
        self.commands = commands or {}
        self.prefix = tel.key_prefix
        self.queue = queue
        self.status = status
        self.config_dict = config_dict
        self.counters = counters
        self.log = log
        self.connect = connect
        self.published = 0
        self.unsent = 0  # dropped while there was no session
        self.errors = 0
        self.handler_errors = 0  # exceptions caught in a query handler (a bug or hostile input): should stay 0
        self.accepted: Counter[str] = Counter()  # commands that acted, by name
        self.refused: Counter[str] = Counter()  # command queries that did not act, by reason
        self.session: Any = None
        self._decl: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._handling: dict[int, int] = {}  # the query handlers running now: thread id → start (monotonic ns)

    def _after_stop(self) -> None:
        self._close()

    def _open(self) -> bool:
        try:
            self.session = zenoh.open(session_config(self.tel, self.connect))
        except Exception as exc:  # zenoh raises its own ZError; the service runs on without telemetry
            self.errors += 1
            self.log.limited("zenoh_open_failed", "zenoh_open_failed", error=str(exc))
            return False
        s = self.session
        self._pubs = {k: s.declare_publisher(f"{self.prefix}/{k}") for k in (*PUBLISHED, "counters")}
        self._decl = [
            s.liveliness().declare_token(f"{self.prefix}/alive"),
            s.declare_queryable(f"{self.prefix}/query/state", lambda q: self._answer(q, "query/state", self._state)),
            s.declare_queryable(f"{self.prefix}/query/config", lambda q: self._answer(q, "query/config", self.config_dict)),
            s.declare_queryable(f"{self.prefix}/query/schemas", lambda q: self._answer(q, "query/schemas", schemas)),
        ]
        self._decl += [
            s.declare_queryable(f"{self.prefix}/cmd/{name}", lambda q, name=name: self._command(q, name))
            for name in self.commands
        ]
        self.log.event("zenoh_open", mode=self.tel.zenoh_mode, prefix=self.prefix)
        return True

    def _state(self) -> dict[str, Any]:
        status = self.status()
        return {} if status is None else to_json(status)

    def health(self) -> WorkerHealth:
        """The publisher thread's health; a query handler running for longer than its last beat counts as its
        progress (a handler blocked in Zenoh's thread wedges the queryables)."""
        h = super().health()
        handling = list(self._handling.values())
        if not handling or h.progress_ns is None:
            return h
        return WorkerHealth(h.name, h.alive, h.error, min(h.progress_ns, *handling), h.errors)

    def _answer(self, query: Any, key: str, fn: Callable[[], dict[str, Any]]) -> None:
        """Reply on the queryable's own key (never on the query's, which may be a wildcard)."""
        ident = threading.get_ident()
        self._handling[ident] = time.monotonic_ns()
        try:
            query.reply(f"{self.prefix}/{key}", json.dumps(fn(), allow_nan=False))
        except Exception as exc:  # never let a query break the publisher
            self._note_error(exc)
            self.handler_errors += 1
            self.log.limited("zenoh_reply_failed", "zenoh_reply_failed", error=repr(exc))
        finally:
            self._handling.pop(ident, None)

    def _command(self, query: Any, name: str) -> None:
        key = f"{self.prefix}/cmd/{name}"
        try:
            reason = self._refusal(query, key, name)
            if reason is None:
                status = self.status()  # the state the command found: read before the tick can act on it
                state = None if status is None else status.state.value
                self.commands[name]()
                self.accepted[name] += 1
                self.log.event(f"{name}_requested", origin="zenoh")
                self._answer(query, f"cmd/{name}", lambda: {"command": name, "accepted": True, "state": state})
                return
            self.refused[reason] += 1
            self.log.limited(f"zenoh_command_{reason}", "zenoh_command_refused", command=name)
            query.reply_err(json.dumps({"command": name, "accepted": False, "reason": reason}))
        except Exception as exc:  # never let a query break the publisher
            self._note_error(exc)
            self.handler_errors += 1
            self.log.limited("zenoh_command_failed", "zenoh_command_failed", command=name, error=repr(exc))

    @staticmethod
    def _refusal(query: Any, key: str, name: str) -> str | None:
        """Why this query may not act as command ``name`` on ``key`` (None: it may)."""
        if str(query.key_expr) != key:
            return "wildcard"
        payload = query.payload
        if payload is None:
            return "no_payload"
        if payload.to_bytes() != name.encode():
            return "wrong_payload"
        return None

    def _close(self) -> None:
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decl = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None

    def _run(self) -> None:
        next_counters = time.monotonic()
        while not self._stop.is_set():
            self._beat()
            if self.session is None and not self._open():
                for _ in range(10):  # a second before the next try, its progress marked (it is waiting, not wedged)
                    if self._stop.wait(0.1):
                        break
                    self._beat()
                self.unsent += len(self.queue.get_all(timeout_s=0.0))  # no session: what came is dropped, counted
                continue
            for item in self.queue.get_all(timeout_s=0.1):
                pub = self._pubs.get(item.topic)
                if pub is None:
                    continue
                try:
                    pub.put(item.json())
                    self.published += 1
                except Exception as exc:
                    self._note_error(exc)
                    self.errors += 1
                    self.log.limited("zenoh_put_failed", "zenoh_put_failed", error=str(exc))
            if time.monotonic() >= next_counters:
                next_counters = time.monotonic() + 1.0
                try:
                    rejected = self.counters()
                    self._pubs["counters"].put(json.dumps({} if rejected is None else to_json(rejected)))
                except Exception as exc:
                    self._note_error(exc)
                    self.errors += 1

    def snapshot(self) -> ZenohCounts:
        return ZenohCounts(
            self.published,
            self.errors,
            self.queue.dropped,
            self.unsent,
            self.session is not None,
            self.handler_errors,
            Counts.of(self.accepted),
            Counts.of(self.refused),
        )

    def refusals(self) -> dict[str, int]:
        """Refused command queries by reason (the service's rejected-input counters)."""
        return {f"command_{reason}": n for reason, n in dict(self.refused).items()}


def schemas() -> dict[str, Any]:
    """What ``query/schemas`` answers: the schema version, and per key its schema name and JSON schema."""
    keys = {k: {"name": name, "schema": schema} for k, (name, schema) in TOPICS.items() if k in PUBLISHED}
    keys["counters"] = {"name": "tvc.Counters", "schema": COUNTERS_SCHEMA}
    return {"schema_version": SCHEMA_VERSION, "keys": keys}


def example_config_path() -> Path:
    from tvc.config import data_path

    return data_path("zenoh-tls-example.json5")
