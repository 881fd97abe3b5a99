"""Adapter: telemetry on Eclipse Zenoh, in its own thread behind a bounded queue.

Keys below ``telemetry.key_prefix`` (default ``auv/tvc``): ``state`` (the sampled status, JSON),
``events`` (state changes and faults as they happen), ``setpoints`` (as received), ``legs``, ``tf``, ``log``,
``scene`` (the same messages and schemas as the recording, ``tvc.io.telemetry.TOPICS``), and ``counters``
(rejected inputs, 1 Hz, ``tvc.Counters``). A liveliness token ``alive`` while the service runs; the
queryables ``query/state``, ``query/config`` and ``query/schemas`` (the schema version, and every key's
schema name and schema); with ``telemetry.zenoh_commands``, the queryables ``cmd/estop`` and ``cmd/clear``
(a get is the request, the reply its acknowledgement). Multicast scouting is always off; endpoints come from
the configuration (loopback by default). When the session cannot open (a client whose router is down) the
thread retries every second; a router that dies and returns is reconnected by Zenoh itself. The control
loop never waits: the queue drops its oldest item when Zenoh is slow.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from tvc.config import TelemetryConfig
from tvc.control.status import Rejected, TickStatus, ZenohCounts
from tvc.io.log import EventLog
from tvc.io.records import to_json
from tvc.io.telemetry import COUNTERS_SCHEMA, SCHEMA_VERSION, TOPICS, BoundedQueue
from tvc.io.worker import Worker

PUBLISHED = ("state", "events", "setpoints", "legs", "tf", "log", "scene")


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


class ZenohPublisher(Worker):
    thread_name = "zenoh"
    stop_timeout_s = 5.0

    def __init__(
        self,
        tel: TelemetryConfig,
        queue: BoundedQueue,
        status: Callable[[], TickStatus | None],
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
        self.session: Any = None
        self._decl: list[Any] = []
        self._pubs: dict[str, Any] = {}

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
            s.declare_queryable(f"{self.prefix}/query/state", lambda q: self._reply(q, self._state)),
            s.declare_queryable(f"{self.prefix}/query/config", lambda q: self._reply(q, self.config_dict)),
            s.declare_queryable(f"{self.prefix}/query/schemas", lambda q: self._reply(q, schemas)),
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

    def _reply(self, query: Any, fn: Callable[[], dict[str, Any]]) -> None:
        try:
            query.reply(query.key_expr, json.dumps(fn(), allow_nan=False))
        except Exception as exc:  # never let a query break the publisher
            self.errors += 1
            self.log.event("zenoh_reply_failed", level="warning", error=str(exc))

    def _command(self, query: Any, name: str) -> None:
        self.commands[name]()
        self.log.event(f"{name}_requested", origin="zenoh")
        status = self.status()
        state = None if status is None else status.state.value
        self._reply(query, lambda: {"command": name, "accepted": True, "state": state})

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
            if self.session is None and not self._open():
                self._stop.wait(1.0)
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
                    self.errors += 1
                    self.log.limited("zenoh_put_failed", "zenoh_put_failed", error=str(exc))
            if time.monotonic() >= next_counters:
                next_counters = time.monotonic() + 1.0
                try:
                    rejected = self.counters()
                    self._pubs["counters"].put(json.dumps({} if rejected is None else to_json(rejected)))
                except Exception:
                    self.errors += 1

    def snapshot(self) -> ZenohCounts:
        return ZenohCounts(self.published, self.errors, self.queue.dropped, self.unsent, self.session is not None)


def schemas() -> dict[str, Any]:
    """What ``query/schemas`` answers: the schema version, and per key its schema name and JSON schema."""
    keys = {k: {"name": name, "schema": schema} for k, (name, schema) in TOPICS.items() if k in PUBLISHED}
    keys["counters"] = {"name": "tvc.Counters", "schema": COUNTERS_SCHEMA}
    return {"schema_version": SCHEMA_VERSION, "keys": keys}


def example_config_path() -> Path:
    from tvc.config import data_path

    return data_path("zenoh-tls-example.json5")
