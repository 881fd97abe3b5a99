"""What the service publishes and records: the topics and their schemas, and the bounded handoff from the loop.

The control loop calls ``TelemetryHub.__call__`` once per tick (it is a service sink). The hub samples the
status at ``state_rate_hz`` on a fixed schedule (slot ``k`` at ``t0 + k·period``, so the rate does not drift
with the loop's jitter), passes events at once, and puts both into one bounded queue per consumer (Zenoh
publisher, MCAP recorder, ...); a full queue drops its oldest item and counts it. Nothing here blocks. An item
carries its frozen record and how to make its JSON data (``tvc.io.records.to_json``, the transform, the scene):
the data and then the bytes are made once, by the first consumer that asks (``Item.payload``, ``Item.json``), in
that consumer's thread, not on the loop's (there they took about a tenth of the loop's CPU: 0.2-0.3 ms a sample
at 20 Hz on this host). Python work in the consumer threads is still kept small: while one of them holds the
GIL, the loop's wake-up waits (at most the one sample's JSON, well under a period).

``TOPICS`` maps each topic to its schema name and JSON schema; the ``tvc.*`` schemas are generated from the
records (``tvc.io.records``), the ``foxglove.*`` ones are Foxglove's own. ``SCHEMA_VERSION`` is carried in
each ``tvc.*`` schema's ``$comment``, in the MCAP metadata and channel metadata, and on Zenoh's
``query/schemas``; docs/telemetry.md says what changed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property, partial
from typing import Annotated, Any

import msgspec

from tvc.control.setpoint import Setpoint
from tvc.control.status import EVENT_TYPES, Counts, Event, LoadsRecord, TickStatus
from tvc.io.counts import Rejected, ServiceStatus, TelemetryCounts
from tvc.io.foxglove_views import SceneBuilder, frame_transform, log_message, official_schema
from tvc.io.records import record_schema, to_json, union_schema

SCHEMA_VERSION = 2  # 1: the hand-written schemas with null unions (until 2026-12); 2: generated from the records
_VERSION_NOTE = f"tvc telemetry schema version {SCHEMA_VERSION}"
_STAMP = {"stamp_ns": {"type": "integer", "description": "monotonic time of the tick (or of arrival), ns"}}


@dataclass(frozen=True, slots=True)
class LegsSample:
    """Leg lengths, shaped for Foxglove's plot panel: /tvc/legs.measured_mm[0] etc."""

    measured_mm: tuple[float, float, float]
    stroke_mm: Annotated[tuple[float, float], "the configured stroke (min, max)"]
    target_mm: Annotated[tuple[float, float, float] | None, "left out when no target was sent (waiting, disabled, e-stop)"] = None


@dataclass(frozen=True, slots=True)
class SetpointSample:
    """A setpoint as received (before any limit)."""

    mode: Annotated[str, "angle, rate or neutral"]
    origin: str
    alpha_deg: float
    beta_deg: float
    alpha_rate_dps: float
    beta_rate_dps: float


@dataclass(frozen=True, slots=True)
class CanFrameSample:
    """A CAN frame as sent or received (with telemetry.record_can)."""

    id: int
    data: Annotated[str, "hex"]
    tx: Annotated[bool, "sent by the service"]
    extended: bool
    error: Annotated[bool, "an error frame"]


def _tvc(cls: type, title: str, description: str = "") -> dict[str, Any]:
    return record_schema(cls, title, description, prefix=_STAMP, comment=_VERSION_NOTE)


STATE_SCHEMA = _tvc(ServiceStatus, "tvc.State", "The service's state, sampled from the control loop")
EVENT_SCHEMA = union_schema(
    EVENT_TYPES,
    "tvc.Event",
    "A state change, a fault or a fault cleared, the setpoint stream received, lost or resumed, "
    "the actuators' gains read (or the configured ones kept)",
    "event",
    prefix=_STAMP,
    comment=_VERSION_NOTE,
)
SETPOINT_SCHEMA = _tvc(SetpointSample, "tvc.Setpoint")
LEGS_SCHEMA = _tvc(LegsSample, "tvc.Legs")
CAN_SCHEMA = _tvc(CanFrameSample, "tvc.CanFrame")
LOADS_SCHEMA = _tvc(
    LoadsRecord,
    "tvc.Loads",
    "Thrust and lateral load estimated from the legs' forces, and the fouling and friction tests (50 Hz)",
)
COUNTERS_SCHEMA = record_schema(Rejected, "tvc.Counters", comment=_VERSION_NOTE)  # Zenoh ``counters`` only, 1 Hz

# topic → (schema name, schema); keys below the prefix for Zenoh, the same names as MCAP topics (``channel_topic``)
TOPICS: dict[str, tuple[str, dict[str, Any]]] = {
    "state": ("tvc.State", STATE_SCHEMA),
    "events": ("tvc.Event", EVENT_SCHEMA),
    "setpoints": ("tvc.Setpoint", SETPOINT_SCHEMA),
    "legs": ("tvc.Legs", LEGS_SCHEMA),
    "can": ("tvc.CanFrame", CAN_SCHEMA),
    "loads": ("tvc.Loads", LOADS_SCHEMA),
    "tf": ("foxglove.FrameTransform", official_schema("foxglove.FrameTransform")),
    "log": ("foxglove.Log", official_schema("foxglove.Log")),
    "scene": ("foxglove.SceneUpdate", official_schema("foxglove.SceneUpdate")),
}


def channel_topic(topic: str) -> str:
    """The MCAP and Foxglove topic of a telemetry topic: ``/tf`` for the transforms, else ``/tvc/<topic>``."""
    return "/tf" if topic == "tf" else f"/tvc/{topic}"


@dataclass(frozen=True)
class Item:
    """One message for the consumers: JSON data (a record through ``to_json``, or a foxglove.* message), or what
    makes it (a function of frozen records only), called once by the first consumer that asks for ``payload``."""

    topic: str
    stamp_ns: int  # monotonic
    wall_ns: int
    data: dict[str, Any] | Callable[[], dict[str, Any]]

    @cached_property
    def payload(self) -> dict[str, Any]:
        """The JSON data (made here, in the asking consumer's thread, when ``data`` is its maker)."""
        data = self.data
        return data if isinstance(data, dict) else data()

    @cached_property
    def _bytes(self) -> bytes:
        """The payload as compact JSON, by msgspec: a tenth of ``json.dumps``'s CPU, which the consumer thread making
        it held the interpreter for while the loop waited (state 220 µs, scene 170 µs in the service). Its numbers
        are finite (``to_json`` leaves a non-finite value out)."""
        return msgspec.json.encode(self.payload)

    def json(self) -> bytes:
        return self._bytes


def _scene(builder: SceneBuilder, status: TickStatus, wall_ns: int) -> dict[str, Any]:
    """The scene of a status with an estimate (``SceneBuilder.scene`` is None only without one)."""
    scene = builder.scene(status, wall_ns)
    if scene is None:
        raise ValueError("a scene asked for a status without an estimate")
    return scene


class BoundedQueue:
    """Drop-oldest queue between the loop and one consumer thread."""

    def __init__(self, maxlen: int) -> None:
        self._q: deque[Item] = deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.dropped = 0

    def put(self, item: Item) -> None:
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()

    def put_many(self, items: list[Item]) -> None:
        """As ``put`` for each, in order, with one wake-up of the consumer (each wake-up is a switch of threads)."""
        with self._cv:
            for item in items:
                if len(self._q) == self._q.maxlen:
                    self.dropped += 1
                self._q.append(item)
            self._cv.notify()

    def get_all(self, timeout_s: float) -> list[Item]:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout_s)
            items = list(self._q)
            self._q.clear()
            return items


class TelemetryHub:
    """The service sink: samples the status, forwards events, feeds every consumer's queue."""

    def __init__(
        self, state_rate_hz: float, stroke_mm: tuple[float, float], queue_size: int = 2000, scene: SceneBuilder | None = None
    ) -> None:
        self.period_ns = round(1e9 / state_rate_hz)
        self.stroke_mm = stroke_mm
        self.scene = scene
        self.queues: dict[str, BoundedQueue] = {}
        self.queue_size = queue_size
        self._next_ns: int | None = None

    def queue(self, name: str) -> BoundedQueue:
        q = self.queues[name] = BoundedQueue(self.queue_size)
        return q

    def dropped(self) -> dict[str, int]:
        return {name: q.dropped for name, q in self.queues.items()}

    def put(
        self,
        topic: str,
        payload: dict[str, Any] | Callable[[], dict[str, Any]],
        stamp_ns: int | None = None,
        wall_ns: int | None = None,
    ) -> None:
        """A message as JSON data (foxglove.* topics), or its maker (``Item.data``), to every consumer."""
        now = time.monotonic_ns() if stamp_ns is None else stamp_ns
        item = Item(topic, now, time.time_ns() if wall_ns is None else wall_ns, payload)
        for q in self.queues.values():
            q.put(item)

    def put_record(self, topic: str, record: Any, stamp_ns: int | None = None, wall_ns: int | None = None, **first: Any) -> None:
        """A record (tvc.* topics), written with ``stamp_ns`` and ``first`` ahead of its fields."""
        now = time.monotonic_ns() if stamp_ns is None else stamp_ns
        self.put(topic, partial(to_json, record, (("stamp_ns", now), *first.items())), now, wall_ns)

    def _due(self, now: int) -> bool:
        """Slot k at t0 + k·period: a sample is taken by the first tick at or after its slot; a stall longer
        than a period restarts the schedule from now (no burst of catch-up samples)."""
        if self._next_ns is not None and now < self._next_ns:
            return False
        nxt = (now if self._next_ns is None else self._next_ns) + self.period_ns
        self._next_ns = nxt if nxt > now else now + self.period_ns
        return True

    def __call__(self, now: int, status: ServiceStatus, events: tuple[Event, ...]) -> None:
        due = self._due(now)
        if not (events or due):
            return
        wall = time.time_ns()
        if events:
            batch: list[Item] = []
            stamp = (("stamp_ns", now),)
            for ev in events:
                batch.append(Item("events", now, wall, partial(to_json, ev, (*stamp, ("event", ev.event.value)))))
                batch.append(Item("log", now, wall, partial(log_message, ev, wall)))
            self._put_all(batch)
        if not due:
            return
        # the records are frozen: their JSON is made later, by the first consumer that asks (``Item.payload``)
        stamp = (("stamp_ns", now),)
        published = replace(status, telemetry=TelemetryCounts(Counts.of(self.dropped())))
        items = [Item("state", now, wall, partial(to_json, published, stamp))]
        if status.legs_measured_mm is not None:
            legs = LegsSample(status.legs_measured_mm, self.stroke_mm, status.legs_target_mm)
            items.append(Item("legs", now, wall, partial(to_json, legs, stamp)))
        if status.estimate is not None:
            items.append(Item("tf", now, wall, partial(frame_transform, status.estimate, wall)))
            if self.scene is not None:  # the scene exists with an estimate (``SceneBuilder.scene``)
                items.append(Item("scene", now, wall, partial(_scene, self.scene, status, wall)))
        self._put_all(items)

    def _put_all(self, items: list[Item]) -> None:
        """A tick's messages to every consumer, one wake-up each."""
        for q in self.queues.values():
            q.put_many(items)

    def setpoint_sink(self, sp: Setpoint) -> None:
        """Every setpoint as received (hooked on the mailbox)."""
        self.put_record(
            "setpoints",
            SetpointSample(
                sp.mode.value,
                sp.origin,
                math.degrees(sp.alpha_rad),
                math.degrees(sp.beta_rad),
                math.degrees(sp.alpha_rate_rads),
                math.degrees(sp.beta_rate_rads),
            ),
            sp.stamp_ns,
        )

    def loads_sink(self, record: LoadsRecord, stamp_ns: int) -> None:
        """Every load estimate (the service's load monitor, 50 Hz; not sampled)."""
        self.put_record("loads", record, stamp_ns)

    def can_sink(self, msg: Any, sent: bool) -> None:
        self.put_record(
            "can", CanFrameSample(msg.arbitration_id, bytes(msg.data).hex(), sent, msg.is_extended_id, msg.is_error_frame)
        )
