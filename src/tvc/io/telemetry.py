"""What the service publishes and records: message shapes (JSON schemas), and the bounded handoff from the loop.

The control loop calls ``TelemetryHub.__call__`` once per tick (it is a service sink). The hub samples the
status at ``state_rate_hz``, passes events at once, and puts both into one bounded queue per consumer
(Zenoh publisher, MCAP recorder); a full queue drops its oldest item and counts it. Nothing here blocks:
the consumers run in their own threads.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from tvc.mechanism.spatial import quaternion_from_matrix, rotation_zyx
from tvc.units import NS_PER_S

STATE_SCHEMA = {
    "title": "tvc.State",
    "type": "object",
    "description": "The service's state, sampled from the control loop",
    "properties": {
        "stamp_ns": {"type": "integer", "description": "monotonic time of the tick, ns"},
        "state": {
            "type": "string",
            "enum": ["waiting", "enabling", "active", "hold", "disabled", "estop", "stopping", "stopped"],
        },
        "faults": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"kind": {"type": "string"}, "leg": {"type": ["integer", "null"]}, "detail": {"type": "string"}},
            },
        },
        "setpoint": {"type": ["object", "null"], "description": "newest setpoint: mode, origin, alpha_deg, beta_deg, age_s"},
        "setpoint_fresh": {"type": "boolean"},
        "limited": {
            "type": ["object", "null"],
            "description": "limited setpoint: alpha_deg, beta_deg, at_limit, rate_limited, requested_deg [2]",
        },
        "correction_deg": {"type": ["array", "null"], "items": {"type": "number"}},
        "feedforward": {
            "type": ["object", "null"],
            "description": "load feedforward: offsets_mm[3] as sent, force_pred_n[3] (statics + inertia), gains_source[3]",
        },
        "estimate": {
            "type": ["object", "null"],
            "description": "FK estimate: alpha_deg, beta_deg, gamma_deg, p_mm[3], residual_mm",
        },
        "legs_target_mm": {"type": ["array", "null"], "items": {"type": "number"}},
        "legs_measured_mm": {"type": "array", "items": {"type": ["number", "null"]}},
        "forces_n": {"type": "array", "items": {"type": ["number", "null"]}},
        "actuators": {"type": "array", "description": "per leg: firmware state, feedback flags, counter"},
        "heartbeats": {"type": "array", "description": "per leg: firmware state, error flags, rejected frames"},
        "counters": {
            "type": "object",
            "description": "ticks, fk_failures, clamped_ticks, leg_step_limited, setpoint_timeouts, stroke_clamped",
        },
        "loop": {
            "type": "object",
            "description": "rate_hz, ticks, late_ticks, resyncs, last_period_ms, tick_work_us, max_tick_work_us",
        },
        "rejected": {"type": "object", "description": "rejected inputs by interface: can, can_send_errors, setpoints, mavlink"},
        "telemetry": {"type": "object", "description": "dropped items per consumer queue"},
        "io": {"type": "object", "description": "recorder (written, dropped, failed, files) and zenoh (published, errors, open)"},
    },
    "required": ["stamp_ns", "state"],
}
EVENT_SCHEMA = {
    "title": "tvc.Event",
    "type": "object",
    "description": "A state change, a fault or a fault cleared, the setpoint stream received, lost or resumed, "
    "the actuators' gains read (or the configured ones kept)",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "event": {"type": "string", "enum": ["state", "fault", "fault_cleared", "setpoint", "actuator_gains"]},
        "state": {"type": "string"},
        "previous": {"type": "string"},
        "kind": {"type": "string", "description": "the fault; for setpoint: received, lost, resumed"},
        "leg": {"type": ["integer", "null"]},
        "detail": {"type": "string"},
        "origin": {"type": ["string", "null"]},
        "faults": {"type": "array", "description": "state: the faults active at the change"},
        "source": {"type": "string", "description": "actuator_gains: read, or configured"},
        "kp": {"type": "number", "description": "actuator_gains: N/m (also ki N/(m·s), kd N·s/m)"},
    },
    "required": ["stamp_ns", "event"],
}
SETPOINT_SCHEMA = {
    "title": "tvc.Setpoint",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "mode": {"type": "string"},
        "origin": {"type": "string"},
        "alpha_deg": {"type": "number"},
        "beta_deg": {"type": "number"},
        "alpha_rate_dps": {"type": "number"},
        "beta_rate_dps": {"type": "number"},
    },
}
LEGS_SCHEMA = {
    "title": "tvc.Legs",
    "type": "object",
    "description": "Leg lengths, shaped for Foxglove's plot panel: /tvc/legs.measured_mm[0] etc.",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "target_mm": {
            "type": ["array", "null"],
            "items": {"type": "number"},
            "description": "null when no target was sent that tick (waiting, disabled, e-stop)",
        },
        "measured_mm": {"type": "array", "items": {"type": "number"}},
        "stroke_mm": {"type": "array"},
    },
}
CAN_SCHEMA = {
    "title": "tvc.CanFrame",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "id": {"type": "integer"},
        "data": {"type": "string", "description": "hex"},
        "tx": {"type": "boolean"},
        "extended": {"type": "boolean"},
        "error": {"type": "boolean"},
    },
}
FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": {
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
        },
        "rotation": {
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
        },
    },
}

# topic → (schema name, schema); keys below the prefix for Zenoh, the same names as MCAP topics
TOPICS = {
    "state": ("tvc.State", STATE_SCHEMA),
    "events": ("tvc.Event", EVENT_SCHEMA),
    "setpoints": ("tvc.Setpoint", SETPOINT_SCHEMA),
    "legs": ("tvc.Legs", LEGS_SCHEMA),
    "can": ("tvc.CanFrame", CAN_SCHEMA),
    "tf": ("foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA),
}


def frame_transform(status: dict[str, Any], wall_ns: int) -> dict[str, Any] | None:
    """base → platform from the FK estimate, in metres, for Foxglove's 3D panel."""
    est = status.get("estimate")
    if not est:
        return None
    a, b, g = (math.radians(est[k]) for k in ("alpha_deg", "beta_deg", "gamma_deg"))
    R = rotation_zyx(a, b, g)
    p = est["p_mm"]
    return {
        "timestamp": {"sec": wall_ns // NS_PER_S, "nsec": wall_ns % NS_PER_S},
        "parent_frame_id": "tvc_base",
        "child_frame_id": "tvc_platform",
        "translation": {"x": p[0] / 1000, "y": p[1] / 1000, "z": p[2] / 1000},
        "rotation": dict(zip("wxyz", quaternion_from_matrix(R), strict=True)),
    }


@dataclass
class Item:
    topic: str
    stamp_ns: int  # monotonic
    wall_ns: int
    payload: dict[str, Any]

    def json(self) -> bytes:
        return json.dumps(self.payload, allow_nan=False, default=str, separators=(",", ":")).encode()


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

    def get_all(self, timeout_s: float) -> list[Item]:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout_s)
            items = list(self._q)
            self._q.clear()
            return items


def _clean(value: Any) -> Any:
    """NaN and inf are not JSON: they become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


class TelemetryHub:
    """The service sink: samples the status, forwards events, feeds every consumer's queue."""

    def __init__(self, state_rate_hz: float, stroke_mm: tuple[float, float], queue_size: int = 2000) -> None:
        self.period_ns = int(1e9 / state_rate_hz)
        self.stroke_mm = stroke_mm
        self.queues: dict[str, BoundedQueue] = {}
        self.queue_size = queue_size
        self._next_ns = 0

    def queue(self, name: str) -> BoundedQueue:
        q = self.queues[name] = BoundedQueue(self.queue_size)
        return q

    def dropped(self) -> dict[str, int]:
        return {name: q.dropped for name, q in self.queues.items()}

    def put(self, topic: str, payload: dict[str, Any], stamp_ns: int | None = None) -> None:
        now = time.monotonic_ns() if stamp_ns is None else stamp_ns
        item = Item(topic, now, time.time_ns(), payload)
        for q in self.queues.values():
            q.put(item)

    def __call__(self, now: int, status: dict[str, Any], events: tuple[dict[str, Any], ...]) -> None:
        for ev in events:
            self.put("events", _clean({"stamp_ns": now, **ev}), now)
        if now < self._next_ns or not status:
            return
        self._next_ns = now + self.period_ns
        status["telemetry"] = {"dropped": self.dropped()}
        state = _clean({"stamp_ns": now, **status})
        self.put("state", state, now)
        measured = [m for m in status.get("legs_measured_mm", []) if m is not None]
        if len(measured) == 3:
            self.put(
                "legs",
                {
                    "stamp_ns": now,
                    "target_mm": status.get("legs_target_mm"),  # null: none sent this tick
                    "measured_mm": measured,
                    "stroke_mm": list(self.stroke_mm),
                },
                now,
            )
        tf = frame_transform(status, time.time_ns())
        if tf is not None:
            self.put("tf", tf, now)

    def setpoint_sink(self, sp: Any) -> None:
        """Every setpoint as received (hooked on the mailbox)."""
        self.put(
            "setpoints",
            {
                "stamp_ns": sp.stamp_ns,
                "mode": sp.mode.value,
                "origin": sp.origin,
                "alpha_deg": math.degrees(sp.alpha_rad),
                "beta_deg": math.degrees(sp.beta_rad),
                "alpha_rate_dps": math.degrees(sp.alpha_rate_rads),
                "beta_rate_dps": math.degrees(sp.beta_rate_rads),
            },
            sp.stamp_ns,
        )

    def can_sink(self, msg: Any, sent: bool) -> None:
        self.put(
            "can",
            {
                "stamp_ns": time.monotonic_ns(),
                "id": msg.arbitration_id,
                "data": bytes(msg.data).hex(),
                "tx": sent,
                "extended": msg.is_extended_id,
                "error": msg.is_error_frame,
            },
        )
