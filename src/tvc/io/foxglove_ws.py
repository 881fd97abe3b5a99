"""Adapter: the live view, the telemetry channels served over the Foxglove WebSocket protocol.

The official ``foxglove-sdk`` (its WebSocket server runs in the SDK's own threads) serves the recording's
channels, with the same topics, schema names and JSON schemas (from ``TOPICS``), to Foxglove or Lichtblick
connected to ``ws://HOST:PORT`` (subprotocol ``foxglove.sdk.v1``). This thread moves items from the hub's
bounded queue to the SDK's channels; the control loop never waits for it. A slow client cannot grow
memory or slow anything: the hub queue drops its oldest item (``dropped``), and the SDK keeps at most
``backlog`` messages per client and drops the oldest (``outbox_full``: its reports of that, counted).
"""

from __future__ import annotations

import json
import logging
import re
import threading
from typing import Any

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener

from tvc.config import host_port
from tvc.io.log import EventLog
from tvc.io.telemetry import TOPICS, BoundedQueue, channel_topic
from tvc.io.worker import Worker

SUBPROTOCOL = "foxglove.sdk.v1"
_DROPPED_SINCE = re.compile(r"(\d+) dropped since last warning")


class _SdkLog(logging.Handler):
    """The SDK logs through Python's ``logging`` (logger ``foxglove``): its warnings go to the event log, and
    each report of a client's full outbox (messages dropped for that client) is counted."""

    def __init__(self, server: FoxgloveServer) -> None:
        super().__init__(logging.INFO)
        self.server = server

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if "outbox" in text and "full" in text:
            self.server.outbox_full += 1
            m = _DROPPED_SINCE.search(text)
            self.server.outbox_dropped_reported += int(m.group(1)) if m else 0
            self.server.log.limited("foxglove_client_slow", "foxglove_client_slow", detail=text)
        elif record.levelno >= logging.WARNING:
            self.server.log.limited(f"foxglove_sdk_{record.levelname.lower()}", "foxglove_sdk", level="warning", detail=text)


class _Listener(ServerListener):
    def __init__(self, server: FoxgloveServer) -> None:
        self.server = server
        self._lock = threading.Lock()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.server.subscriptions.setdefault(client.id, set()).add(channel.topic)
            self.server.subscribes += 1

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            topics = self.server.subscriptions.get(client.id, set())
            topics.discard(channel.topic)
            if not topics:
                self.server.subscriptions.pop(client.id, None)


class FoxgloveServer(Worker):
    thread_name = "foxglove"
    stop_timeout_s = 5.0

    def __init__(
        self,
        address: str,
        queue: BoundedQueue,
        log: EventLog,
        topics: tuple[str, ...] = tuple(TOPICS),
        backlog: int = 256,
    ) -> None:
        super().__init__()
        self.host, self.requested_port = host_port(address, "telemetry.foxglove")
        self.queue = queue
        self.log = log
        self.topics = topics
        self.backlog = backlog
        self.port: int | None = None
        self.logged = 0
        self.errors = 0
        self.outbox_full = 0
        self.outbox_dropped_reported = 0
        self.subscribes = 0
        self.subscriptions: dict[int, set[str]] = {}
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._sdk_log = _SdkLog(self)

    def _on_start(self) -> None:
        sdk_logger = logging.getLogger("foxglove")
        sdk_logger.addHandler(self._sdk_log)
        sdk_logger.propagate = False  # into the event log only, never Python's root logger
        sdk_logger.setLevel(logging.INFO)  # the full-outbox reports are INFO
        context = self._context = foxglove.Context()  # held: the channels close with it
        for topic in self.topics:
            name, schema = TOPICS[topic]
            self._channels[topic] = foxglove.Channel(
                channel_topic(topic),
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json",
                context=context,
            )
        self._server = foxglove.start_server(
            name="tvc",
            host=self.host,
            port=self.requested_port,
            context=context,
            server_listener=_Listener(self),
            message_backlog_size=self.backlog,
        )
        self.port = self._server.port
        self.log.event("foxglove_server", url=f"ws://{self.host}:{self.port}", subprotocol=SUBPROTOCOL, topics=len(self.topics))

    def _run(self) -> None:
        while not self._stop.is_set():
            for item in self.queue.get_all(timeout_s=0.1):
                channel = self._channels.get(item.topic)
                if channel is None:
                    continue
                try:
                    channel.log(item.json(), log_time=item.wall_ns)
                    self.logged += 1
                except Exception as exc:  # the SDK raises its own errors; the live view goes on
                    self.errors += 1
                    self.log.limited("foxglove_log_failed", "foxglove_log_failed", error=str(exc))

    def _after_stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        logging.getLogger("foxglove").removeHandler(self._sdk_log)

    def snapshot(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "logged": self.logged,
            "dropped": self.queue.dropped,
            "errors": self.errors,
            "clients": len(self.subscriptions),
            "subscriptions": sum(len(t) for t in self.subscriptions.values()),
            "outbox_full": self.outbox_full,
            "outbox_dropped_reported": self.outbox_dropped_reported,
        }
