"""Adapter: the MCAP recorder, in its own thread behind a bounded queue.

Files ``tvc-<UTC time>-<n>.mcap`` in the record directory, rotated by size and duration, JSON messages
with JSON-schema channels (the Foxglove schema for the platform pose). Crash safety: the writer closes its
chunk and flushes every ``flush_s`` (0.5 s), so after a kill -9 everything older than about a second is in
complete chunks that a streaming reader reads back (``tvc review`` says the file was not closed). A full
disk or any write error stops the recording with a logged error; the control loop never notices.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from tvc.io.counts import RecorderCounts
from tvc.io.log import EventLog
from tvc.io.telemetry import SCHEMA_VERSION, TOPICS, BoundedQueue, Item, channel_topic
from tvc.io.worker import Worker


class McapRecorder(Worker):
    thread_name = "mcap"
    stop_timeout_s = 5.0

    def __init__(
        self,
        directory: Path,
        queue: BoundedQueue,
        log: EventLog,
        topics: tuple[str, ...] = tuple(TOPICS),
        rotate_bytes: int = 64 * 2**20,
        rotate_s: float = 600.0,
        flush_s: float = 0.5,
        metadata: dict[str, str] | None = None,
    ) -> None:
        super().__init__()
        self.directory = Path(directory)
        self.queue = queue
        self.log = log
        self.topics = topics
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.flush_s = flush_s
        self.metadata = metadata or {}
        self.files: list[Path] = []
        self.written = 0
        self.failed: str | None = None
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._opened_at = 0.0

    # ------------------------------------------------------------------ file handling
    def _open(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        path = self.directory / f"tvc-{stamp}-{len(self.files)}.mcap"
        self._stream = path.open("wb")
        self._writer = Writer(self._stream, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="tvc")
        self._writer.add_metadata("tvc", {**self.metadata, "schema_version": str(SCHEMA_VERSION)})
        self._channels = {}
        for topic in self.topics:
            name, schema = TOPICS[topic]
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=channel_topic(topic),
                message_encoding="json",
                schema_id=sid,
                metadata={"schema_version": str(SCHEMA_VERSION)} if name.startswith("tvc.") else {},
            )
        self._opened_at = time.monotonic()
        self.files.append(path)
        self.log.event("recording", file=str(path))

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
        if self._stream is not None:
            self._stream.close()
        self._writer = self._stream = None

    def _fail(self, exc: Exception) -> None:
        self._note_error(exc)
        self.failed = f"{type(exc).__name__}: {exc}"
        self.log.event("recording_stopped", level="error", error=self.failed, file=str(self.files[-1]) if self.files else None)
        try:
            if self._stream is not None:
                self._stream.close()
        except OSError:
            pass
        self._writer = self._stream = None

    def _after_stop(self) -> None:
        """A thread that died (an exception escaped) left its file open: closed as it is, unfinished (it reads
        back as after a kill -9). A thread still running (wedged) closes it itself when it sees the stop."""
        thread = self._thread
        if thread is not None and not thread.is_alive() and self._stream is not None:
            try:
                self._stream.close()
            except OSError:
                pass
            self._writer = self._stream = None

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        while not self._stop.is_set():
            self._beat()
            items = self.queue.get_all(timeout_s=min(self.flush_s, 0.1))
            if self.failed:
                continue  # stopped for good; keep draining so the queue never grows
            try:
                if self._writer is None:
                    self._open()
                for item in items:
                    self._write(item)
                now = time.monotonic()
                if now >= next_flush:
                    next_flush = now + self.flush_s
                    assert self._writer is not None
                    self._writer.flush()
                if self._stream is not None and (
                    self._stream.tell() >= self.rotate_bytes or now - self._opened_at >= self.rotate_s
                ):
                    self._close()
            except (OSError, ValueError) as exc:
                self._fail(exc)
        if not self.failed:
            try:
                for item in self.queue.get_all(timeout_s=0.0):
                    self._write(item)
                self._close()
            except (OSError, ValueError) as exc:
                self._fail(exc)

    def _write(self, item: Item) -> None:
        channel = self._channels.get(item.topic)
        if channel is None or self._writer is None:
            return
        self._writer.add_message(channel_id=channel, log_time=item.wall_ns, publish_time=item.wall_ns, data=item.json())
        self.written += 1

    def counters(self) -> RecorderCounts:
        return RecorderCounts(self.written, self.queue.dropped, len(self.files), self.failed)


# ---------------------------------------------------------------------- reading back
MAGIC = b"\x89MCAP0\r\n"


class ReviewError(Exception):
    """The input cannot be reviewed (not MCAP, unreadable)."""


@dataclass
class Recording:
    paths: list[Path]
    closed: dict[str, bool] = field(default_factory=dict)
    truncated: dict[str, str] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(default_factory=dict)


def read(paths: list[Path]) -> Recording:
    rec = Recording(paths)
    for path in paths:
        try:
            with path.open("rb") as f:
                head = f.read(8)
                if head != MAGIC:
                    raise ReviewError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
                f.seek(0, 2)
                size = f.tell()
                f.seek(max(0, size - 37))
                tail = f.read(37)  # a closed file ends with a Footer record (opcode 2, length 20) and the magic
                rec.closed[str(path)] = (
                    len(tail) == 37 and tail[-8:] == MAGIC and tail[0] == 0x02 and int.from_bytes(tail[1:9], "little") == 20
                )
                f.seek(0)
                try:
                    # not time-ordered: the ordered reader reads everything first and loses it all at a cut
                    reader = NonSeekingReader(f, validate_crcs=True)
                    for _schema, channel, message in reader.iter_messages(log_time_order=False):
                        try:
                            payload = json.loads(message.data)
                        except ValueError:
                            continue
                        rec.messages.setdefault(channel.topic, []).append((message.log_time, payload))
                except Exception as exc:  # the cut end of an unfinished file: EndOfFile, struct.error, ...
                    rec.truncated[str(path)] = f"{type(exc).__name__}: {exc}"
        except OSError as exc:
            raise ReviewError(f"{path}: {exc.strerror or exc}") from exc
    for msgs in rec.messages.values():
        msgs.sort(key=lambda m: m[0])
    return rec
