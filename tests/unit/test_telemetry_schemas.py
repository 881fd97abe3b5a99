"""Telemetry schemas as Foxglove reads them, every message against its schema, the Foxglove views, the rate.

Messages come from the pure core and the simulator in virtual time (tests.support.rig) through the real
``TelemetryHub``; the recording of a running service is checked the same way in tests/integration/test_telemetry.py.
"""

import json
import math
import random
import re

import can
import jsonschema
import pytest

from tests.support import ROOT
from tests.support.rig import Rig
from tvc.control.status import Counts, GainsEvent, GainsSource, ServiceState
from tvc.control.tick import Requests
from tvc.io.counts import CanBusCounts, IoCounts, LoopView, RecorderCounts, Rejected, SetpointCounts, ZenohCounts, service_status
from tvc.io.foxglove_views import BASE_FRAME, SceneBuilder
from tvc.io.records import to_json
from tvc.io.telemetry import COUNTERS_SCHEMA, SCHEMA_VERSION, TOPICS, TelemetryHub, channel_topic
from tvc.protocol.codec import FaultMode, ParamAnswer, ParamStatus

_STUDIO_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def studio_field_problems(schema, path=""):
    """What Foxglove Studio (and Lichtblick) refuse when they build a JSON channel's field list from its schema:
    an object without ``properties``, a ``type`` that is not one string (``["number", "null"]``), an array
    without ``items`` (or of arrays), a ``oneOf`` that is not an enum of ``const`` values."""
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{path or '<root>'}: an object needs properties"]
    problems = []
    for name, field in schema["properties"].items():
        where = f"{path}.{name}" if path else name
        problems += _field_problems(field, where)
    return problems


def _field_problems(field, where):
    if "oneOf" in field:
        return [] if all("const" in alt for alt in field["oneOf"]) else [f"{where}: a oneOf that is not an enum"]
    t = field.get("type")
    if not isinstance(t, str) or t not in _STUDIO_TYPES:
        return [f"{where}: unsupported type {t!r}"]
    if t == "object":
        return studio_field_problems(field, where)
    if t == "array":
        items = field.get("items")
        if not isinstance(items, dict):
            return [f"{where}: an array without items"]
        if items.get("type") == "array":
            return [f"{where}: an array of arrays"]
        return _field_problems(items, f"{where}[]")
    return []


ALL_SCHEMAS = {name: schema for name, schema in TOPICS.values()} | {"tvc.Counters": COUNTERS_SCHEMA}


def test_the_field_list_rules_catch_what_studio_refused_in_version_1():
    v1_legs = {
        "type": "object",
        "properties": {"target_mm": {"type": ["array", "null"], "items": {"type": "number"}}, "stroke_mm": {"type": "array"}},
    }
    v1_state = {
        "type": "object",
        "properties": {
            "faults": {"type": "array", "items": {"type": "object", "properties": {"leg": {"type": ["integer", "null"]}}}},
            "counters": {"type": "object"},
            "forces_n": {"type": "array", "items": {"type": ["number", "null"]}},
        },
    }
    assert studio_field_problems(v1_legs) == [
        "target_mm: unsupported type ['array', 'null']",
        "stroke_mm: an array without items",
    ]
    assert studio_field_problems(v1_state) == [
        "faults[].leg: unsupported type ['integer', 'null']",
        "counters: an object needs properties",
        "forces_n[]: unsupported type ['number', 'null']",
    ]


@pytest.mark.parametrize("name", sorted(ALL_SCHEMAS))
def test_every_schema_follows_studios_field_list_rules_and_is_a_valid_schema(name):
    schema = ALL_SCHEMAS[name]
    assert studio_field_problems(schema) == []
    jsonschema.Draft7Validator.check_schema(schema)
    assert "null" not in str(schema)
    if name.startswith("tvc."):
        assert schema["$comment"] == f"tvc telemetry schema version {SCHEMA_VERSION}"
        assert schema["title"] == name


def _service_parts(k):
    """What the loop adds to a status (numbers that change with k)."""
    return {
        "loop": LoopView(200.0, k, k // 100, 0, 5.0, 250.0 + k % 7, 900.0),
        "rejected": Rejected(
            Counts.of({"bad_length": k % 3}),
            0,
            CanBusCounts(0, 0, 0),
            SetpointCounts(k, 1, Counts.of({"test_invalid": 2})),
            Counts.of({"not_for_me": 4}),
        ),
        "io": IoCounts(RecorderCounts(k, 0, 1), ZenohCounts(k, 0, 0, 3, k % 2 == 0)),
    }


def published_messages():
    """Boot with a silent actuator, track, a sensor spike (hold), a jam (disable), e-stop and clear, the setpoint
    stream lost and resumed: everything the hub publishes, as JSON data by topic."""
    rig = Rig(monitor=True)
    hub = TelemetryHub(rig.cfg.telemetry.state_rate_hz, (rig.cfg.limits.stroke_min_mm, rig.cfg.limits.stroke_max_mm))
    hub.scene = SceneBuilder(rig.cfg)
    q = hub.queue("test")
    rig.mailbox.listeners.append(hub.setpoint_sink)
    out = []

    def run(seconds, sp=None, requests=None):
        end = rig.now_ns + int(seconds * 1e9)
        while rig.now_ns < end:
            seen = len(rig.loads)
            o = rig.tick(sp(rig.now_ns / 1e9) if callable(sp) else sp, requests)
            requests = None
            hub(rig.now_ns, service_status(o.status, **_service_parts(len(rig.outputs))), o.events)
            for record in rig.loads[seen:]:
                hub.loads_sink(record, rig.now_ns)
            out.extend(q.get_all(0.0))

    rig.sim.inject(3, FaultMode.SILENT)
    run(rig.cfg.control.startup_timeout_s + 0.2)
    rig.sim.inject(3, FaultMode.NONE)
    run(1.0)
    run(2.0, lambda t: rig.angle(10 * math.sin(t), 5 * math.cos(t)))
    rig.sim.inject(2, FaultMode.SENSOR_SPIKE, 4.0)
    run(0.6, rig.angle(5.0, 0.0))
    rig.sim.inject(2, FaultMode.NONE)
    run(1.0, rig.angle(5.0, 0.0))
    run(rig.cfg.control.setpoint_timeout_s + 0.3)
    run(0.5, rig.angle(-5.0, 0.0), Requests(estop=True))
    run(0.5, rig.angle(-5.0, 0.0), Requests(clear=True))
    run(1.5, rig.angle(-5.0, 0.0))
    rig.sim.inject(1, FaultMode.JAM)
    run(4.0, lambda t: rig.angle(12.0, 0.0))  # 15 mm from where leg 1 sticks: its force saturates, the firmware faults
    for sent in (True, False):
        hub.can_sink(can.Message(arbitration_id=0x21, data=b"\x01\x02\x03", is_extended_id=False), sent)
    out.extend(q.get_all(0.0))
    return rig, out


@pytest.fixture(scope="module")
def messages():
    return published_messages()


def test_every_published_message_validates_against_its_channels_schema(messages):
    _, items = messages
    validators = {topic: jsonschema.Draft7Validator(schema) for topic, (_, schema) in TOPICS.items()}
    by_topic = {}
    for item in items:
        validators[item.topic].validate(item.payload)
        by_topic.setdefault(item.topic, []).append(item.payload)
    assert set(by_topic) == set(TOPICS)  # every topic was exercised
    events = {(e["event"], e.get("kind")) for e in by_topic["events"]}
    assert {("state", None), ("fault", "silent"), ("fault", "sensor_jump"), ("fault_cleared", "silent")} <= events
    assert {("setpoint", "received"), ("setpoint", "lost"), ("setpoint", "resumed"), ("fault", "actuator_fault")} <= events
    states = {s["state"] for s in by_topic["state"]}
    assert {"waiting", "enabling", "active", "hold", "estop"} <= states
    waiting = next(s for s in by_topic["state"] if s["state"] == "waiting" and not s["actuators"][2]["heard"])
    assert set(waiting["actuators"][2]) == {"leg", "heard"}  # nothing heard yet: nothing else is said
    assert "legs_measured_mm" not in waiting and "estimate" not in waiting  # left out, never null
    silent = next(e for e in by_topic["events"] if e.get("kind") == "silent")
    assert silent["leg"] == 2 and silent["action"] == "hold"


def test_events_are_logged_with_their_level_in_foxglove_log(messages):
    _, items = messages
    events = [i.payload for i in items if i.topic == "events"]
    logs = [i.payload for i in items if i.topic == "log"]
    assert len(logs) == len(events)
    levels = {}
    for e, entry in zip(events, logs):
        levels.setdefault((e["event"], e.get("kind"), e.get("action")), set()).add(entry["level"])
    info, warning, error = 2, 3, 4  # foxglove.LogLevel
    assert levels[("state", None, None)] == {info}
    assert levels[("fault", "silent", "hold")] == {warning} and levels[("fault", "actuator_fault", "disable")] == {error}
    assert levels[("setpoint", "lost", None)] == {warning} and levels[("setpoint", "received", None)] == {info}
    assert levels[("fault_cleared", "silent", None)] == {info}
    first_state = next(entry for e, entry in zip(events, logs) if e["event"] == "state")
    assert first_state["message"] == "state waiting → enabling" and first_state["name"] == "tvc.state"


def test_the_scene_draws_each_leg_between_its_joints_and_colours_it_by_its_actuator(messages):
    _, items = messages
    states = {i.wall_ns: i.payload for i in items if i.topic == "state"}
    scenes = [(states[i.wall_ns], i.payload) for i in items if i.topic == "scene"]
    assert len(scenes) > 100
    worst_mm = 0.0
    colours = set()
    for state, scene in scenes:
        legs = next(e for e in scene["entities"] if e["id"] == "legs")
        assert legs["frame_id"] == "tvc_base" and [e["frame_id"] for e in scene["entities"]].count("tvc_platform") == 1
        for k, line in enumerate(legs["lines"]):
            drawn_mm = 1000 * math.dist(*((p["x"], p["y"], p["z"]) for p in line["points"]))
            measured = state["actuators"][k].get("length_mm")
            if measured is not None and state["estimate"]["residual_mm"] < 1e-3:
                worst_mm = max(worst_mm, abs(drawn_mm - measured))
            colours.add((state["actuators"][k].get("state"), tuple(round(line["color"][c], 2) for c in "rgb")))
    assert worst_mm < 0.05  # the legs are drawn as long as they are measured
    by_state = {s for s, _ in colours}
    assert {"ENABLED", "IDLE", "ESTOP"} <= by_state
    assert all(rgb == (0.9, 0.1, 0.1) for s, rgb in colours if s in ("FAULT", "ESTOP"))
    assert all(rgb == (0.6, 0.6, 0.6) for s, rgb in colours if s == "IDLE")
    assert len({rgb for s, rgb in colours if s == "ENABLED"}) > 3  # green to red with the load


@pytest.mark.parametrize("rate_hz", [20.0, 12.5, 50.0])
def test_the_state_rate_is_the_parameter_within_1_percent_over_60_s_of_a_jittery_loop(rate_hz):
    rig = Rig().active()
    status = service_status(rig.outputs[-1].status)
    assert status.state == ServiceState.ACTIVE
    hub = TelemetryHub(rate_hz, (200.0, 300.0))
    q = hub.queue("test")
    rnd = random.Random(13)
    period_ns, stamps = 5_000_000, []
    for k in range(60 * 200):
        late_ns = rnd.choice((0, 0, 0, 0, 3_000_000)) + rnd.randrange(1_500_000)  # wake-up jitter, some late ticks
        hub(k * period_ns + late_ns, status, ())
        stamps += [i.stamp_ns for i in q.get_all(0.0) if i.topic == "state"]
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    assert rate == pytest.approx(rate_hz, rel=0.01)
    assert len(stamps) == pytest.approx(60 * rate_hz, rel=0.01)


def test_one_serializer_leaves_out_what_does_not_exist():
    rig = Rig()
    out = rig.tick()
    data = to_json(out.status)
    assert data["state"] == "waiting" and data["actuators"][0] == {"leg": 0, "heard": False}
    assert not {"setpoint", "limited", "estimate", "legs_target_mm", "legs_measured_mm", "loop"} & set(data)
    assert to_json(service_status(out.status, io=IoCounts(recorder=RecorderCounts(1, 0, 1))))["io"] == {
        "recorder": {"written": 1, "dropped": 0, "files": 1}
    }


def test_the_hub_leaves_each_samples_json_to_the_first_consumer_that_asks(monkeypatch):
    """The loop's thread only queues the frozen records: ``to_json`` runs when a consumer reads ``payload``, once."""
    import tvc.io.telemetry as telemetry

    rig = Rig()
    hub = TelemetryHub(rig.cfg.telemetry.state_rate_hz, (rig.cfg.limits.stroke_min_mm, rig.cfg.limits.stroke_max_mm))
    hub.scene = SceneBuilder(rig.cfg)
    first, second = hub.queue("first"), hub.queue("second")
    while rig.now_ns < 3e9:  # tracking: a state sample has legs, an estimate, a transform and a scene
        status = rig.tick(rig.angle(5.0, 0.0)).status
    calls = []

    def counted(record, prefix=()):
        calls.append(type(record).__name__)
        return to_json(record, prefix)

    monkeypatch.setattr(telemetry, "to_json", counted)
    hub(rig.now_ns + 10**9, service_status(status), ())
    items, others = first.get_all(0.0), second.get_all(0.0)
    assert [i.topic for i in items] == ["state", "legs", "tf", "scene"] and calls == []
    assert [i is j for i, j in zip(items, others, strict=True)] == [True] * 4  # one item for every consumer
    state = items[0].payload
    assert calls == ["ServiceStatus"] and state["stamp_ns"] == rig.now_ns + 10**9
    assert state["estimate"] == to_json(status)["estimate"] and others[0].payload is state and calls == ["ServiceStatus"]
    assert json.loads(others[0].json()) == state and items[3].payload["entities"][1]["id"] == "legs"


def _field(path):
    """A Foxglove message path (``/tvc/state.setpoint.alpha_deg``, ``/tvc/legs.measured_mm[0]``) → its schema node."""
    topic, _, rest = path.partition(".")
    name, node = {channel_topic(t): v for t, v in TOPICS.items()}[topic]
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", rest):
        node = node["items"] if part.startswith("[") else node["properties"][part]
    return name, node


def test_the_layout_shows_fields_that_exist_in_the_recordings_schemas():
    layout = json.loads((ROOT / "config" / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel is placed, none twice
    kinds = {pid.split("!")[0] for pid in panels}
    assert kinds == {"3D", "Plot", "StateTransitions", "RosOut"}
    plotted = [p["value"] for pid, c in panels.items() if pid.startswith("Plot!") for p in c["paths"]]
    assert all(_field(v)[1]["type"] == "number" for v in plotted)
    assert {"/tvc/state.setpoint.alpha_deg", "/tvc/state.limited.alpha_deg", "/tvc/state.estimate.alpha_deg"} <= set(plotted)
    assert {"/tvc/legs.measured_mm[2]", "/tvc/legs.target_mm[2]", "/tvc/state.forces_n[2]"} <= set(plotted)
    states = [p["value"] for p in panels["StateTransitions!state"]["paths"]]
    assert all(_field(v)[1]["type"] == "string" and "enum" in _field(v)[1] for v in states)
    assert _field(panels["RosOut!log"]["topicToRender"])[0] == "foxglove.Log"
    scene = panels["3D!tvc"]
    assert {_field(t)[0] for t in scene["topics"]} == {"foxglove.SceneUpdate", "foxglove.FrameTransform"}
    assert scene["followTf"] == BASE_FRAME


def test_the_field_reference_in_docs_telemetry_md_is_generated_from_the_schemas():
    from tvc.io.telemetry_doc import render_tables

    text = (ROOT / "docs" / "telemetry.md").read_text()
    assert render_tables() in text, "run `python -m tvc.io.telemetry_doc docs/telemetry.md`"
    assert "| `faults[k].leg` | integer | when known |" in text and "`actuators[k].length_mm`" in text


def test_review_reads_version_2_and_version_1_states_alike():
    from pathlib import Path

    from tvc.tools.review import Recording, _flat, _series

    v1 = {
        "state": "hold",
        "legs_measured_mm": [300.0, None, 310.0],
        "forces_n": [90.0, None, 95.0],
        "actuators": [{"state": "ENABLED"}, None, {"state": "HOLDING"}],
    }
    heard = {"heard": True, "state": "ENABLED", "length_mm": 300.0, "force_n": 90.0}
    v2 = {
        "state": "hold",
        "actuators": [
            {"leg": 0, **heard},
            {"leg": 1, "heard": False},
            {**heard, "leg": 2, "state": "HOLDING", "length_mm": 310.0},
        ],
    }
    for state in (v1, v2):
        s = _series(Recording([Path("x.mcap")], messages={"/tvc/state": [(0, state)]}))
        assert [s[f"A{k}"][0] for k in range(3)] == ["ENABLED", None, "HOLDING"]
        assert s["L0"][0] == 300.0 and math.isnan(s["L1"][0]) and s["L2"][0] == 310.0
        assert math.isnan(s["F1"][0]) and s["F0"][0] == 90.0
    v1_rejected = {"setpoints": {"accepted": 5, "rejected_mavlink_bad": 2}, "can": {"bad_length": 1}}
    v2_rejected = {"setpoints": {"accepted": 5, "superseded": 0, "rejected": {"mavlink_bad": 2}}, "can": {"bad_length": 1}}
    assert _flat(v1_rejected)["setpoints.rejected_mavlink_bad"] == 2 and _flat(v2_rejected)["setpoints.rejected.mavlink_bad"] == 2


def test_the_feedforward_status_and_the_gains_events_validate_and_are_logged_with_their_level():
    """With control.load_feedforward on: legs 1 and 2 answer the gain reads, leg 3 does not (an older firmware)."""
    rig = Rig(control={"load_feedforward": True})
    quiet = rig.sim.nodes[2]
    quiet._param_read = lambda pid, fw=quiet: fw.pending.append(ParamAnswer(fw.node, pid, ParamStatus.UNKNOWN_PARAM, 0.0))
    hub = TelemetryHub(rig.cfg.telemetry.state_rate_hz, (rig.cfg.limits.stroke_min_mm, rig.cfg.limits.stroke_max_mm))
    q = hub.queue("test")
    items = []
    rig.active()  # the reads are answered while it enables: those events are handed on together
    hub(rig.now_ns, service_status(rig.outputs[-1].status), tuple(e for o in rig.outputs for e in o.events))
    end = rig.now_ns + int(3.5e9)
    while rig.now_ns < end:
        o = rig.tick(rig.angle(8.0 * math.sin(rig.now_ns / 1e9), 0.0))
        hub(rig.now_ns, service_status(o.status), o.events)
        items.extend(q.get_all(0.0))
    gains = [e for o in rig.outputs for e in o.events if isinstance(e, GainsEvent)]
    assert [(e.leg, e.source, e.unanswered) for e in gains] == [
        (0, GainsSource.READ, ()),
        (1, GainsSource.READ, ()),
        (None, GainsSource.CONFIGURED, (2,)),
    ]
    validators = {topic: jsonschema.Draft7Validator(schema) for topic, (_, schema) in TOPICS.items()}
    for item in items:
        validators[item.topic].validate(item.payload)
    ff = [i.payload["feedforward"] for i in items if i.topic == "state" and "feedforward" in i.payload]
    assert ff and ff[-1]["gains_source"] == ["read", "read", "configured"]
    events = [i.payload for i in items if i.topic == "events"]
    logs = [i.payload for i in items if i.topic == "log"]
    info, warning = 2, 3  # foxglove.LogLevel
    levels = [(e["source"], entry["level"]) for e, entry in zip(events, logs) if e["event"] == "actuator_gains"]
    assert levels == [("read", info), ("read", info), ("configured", warning)]
    configured = next(e for e in events if e.get("source") == "configured")
    assert configured["unanswered"] == [2] and "leg" not in configured and "kp" not in configured
    assert all(entry["name"] == "tvc.actuator_gains" for e, entry in zip(events, logs) if e["event"] == "actuator_gains")
