"""The ``loads`` record (issue 16.5) through the telemetry hub into a real MCAP file, read back and validated."""

import json
import math
import os

import jsonschema
from mcap.reader import make_reader

from firmware_sim.plant import ExtraLoads
from tests.support.loop_health import Mark, assert_never_held
from tests.support.response import duct_rig
from tests.support.waits import until
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.io.counts import service_status
from tvc.io.log import EventLog
from tvc.io.recorder import McapRecorder
from tvc.io.telemetry import TOPICS, TelemetryHub


def test_loads_and_a_fouling_event_read_back_from_an_mcap_file(tmp_path):
    rig = duct_rig(monitor=True, platform={"thrust_n": 150.0}).active()
    hub = TelemetryHub(rig.cfg.telemetry.state_rate_hz, (rig.cfg.limits.stroke_min_mm, rig.cfg.limits.stroke_max_mm))
    with open(os.devnull, "w") as null:
        recorder = McapRecorder(tmp_path, hub.queue("mcap"), EventLog("tvc", null), tuple(TOPICS), flush_s=0.05).start()
        try:
            tilt = Setpoint(SetpointMode.ANGLE, 0, "test", math.radians(6.0), math.radians(-4.0))
            for k in range(round(4.0 * rig.cfg.control.rate_hz)):
                if k == round(1.5 * rig.cfg.control.rate_hz):
                    rig.sim.set_extra_loads(ExtraLoads(lateral_n=(0.0, 25.0)))  # a rope pulls along j
                seen = len(rig.loads)
                o = rig.tick(Setpoint(tilt.mode, rig.now_ns, tilt.origin, tilt.alpha_rad, tilt.beta_rad))
                hub(rig.now_ns, service_status(o.status), o.events)
                for record in rig.loads[seen:]:
                    hub.loads_sink(record, rig.now_ns)
        finally:
            recorder.stop()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1 and recorder.failed is None
    with files[0].open("rb") as f:
        reader = make_reader(f)
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        schemas = reader.get_summary().schemas
        loads, events = [], []
        for schema, channel, message in reader.iter_messages(topics=["/tvc/loads", "/tvc/events"]):
            payload = json.loads(message.data)
            jsonschema.Draft7Validator(json.loads(schema.data)).validate(payload)
            (loads if channel.topic == "/tvc/loads" else events).append(payload)
    assert schemas[channels["/tvc/loads"].schema_id].name == "tvc.Loads"
    rate_hz = (len(loads) - 1) / ((loads[-1]["stamp_ns"] - loads[0]["stamp_ns"]) / 1e9)
    assert 48.0 <= rate_hz <= 52.0  # every estimate, 50 Hz
    before = [m for m in loads if m["estimate_ns"] < rig.now_ns - 2.6e9]
    after = [m for m in loads if m["estimate_ns"] > rig.now_ns - 1.5e9]
    assert before and after
    assert abs(sum(m["thrust_n"] for m in before) / len(before) - 150.0) <= 5.0
    lateral_j = sum(m["lateral_n"][1] for m in after) / len(after)
    assert 20.0 <= lateral_j <= 30.0  # the 25 N rope, read back
    assert all(len(m["force_measured_n"]) == 3 and len(m["force_predicted_n"]) == 3 for m in loads)
    assert all(m["duct_score"] < m["threshold"] for m in before) and max(m["duct_score"] for m in after) > after[0]["threshold"]
    assert after[-1]["findings"] == [{"kind": "duct_fouling", "detail": after[-1]["findings"][0]["detail"]}]
    fouled = [e for e in events if e.get("kind") == "duct_fouling"]
    assert len(fouled) == 1 and fouled[0]["event"] == "fault" and fouled[0]["action"] == "report"
    print(
        f"\n[report] /tvc/loads read back: {len(loads)} messages at {rate_hz:.1f} Hz, lateral j {lateral_j:.1f} N "
        f"for a 25 N rope; the fouling event: {fouled[0]['detail']}"
    )


def test_the_service_estimates_after_the_ticks_work_at_most_at_50_hz(tmp_path, capsys):
    """`tvc run --with-sim --script demo` in this process: the load monitor runs in the loop's thread after each
    tick's measured work, in the slack before the next deadline, one estimate every four ticks at most. Its rate
    (50 Hz) is the virtual-time test's (above); its rate and the loop's late ticks in wall time are the host's:
    `tests/bench/run.py --service` measures them (docs/benchmarks.md)."""
    from tests.support.rig import RunningService

    overrides = {
        "mavlink": {"enabled": False},
        "telemetry": {"zenoh_enabled": False, "record": False},
        "control": {"load_monitor": True},
    }
    with RunningService(tmp_path, overrides, script_name="demo") as run:
        stats = run.service.stats
        start = Mark.of(stats)
        assert until(lambda: stats.loads_records >= 25, 60.0), stats.loads_records  # made, whatever the host's speed
        assert_never_held(stats, start)
        ticks, late, estimates = stats.ticks, stats.late_ticks, stats.loads_records
        deferred, work_us, loads_ms = stats.loads_deferred, stats.max_tick_work_ns / 1e3, stats.max_loads_work_ns / 1e6
    with capsys.disabled():
        print(
            f"\n[report] service: {ticks} ticks, {late} late, {estimates} load records "
            f"({deferred} halves put off to the next tick's slack), longest half {loads_ms:.2f} ms, "
            f"longest tick work {work_us:.0f} µs"
        )
    # two halves, each in a tick's slack after the tick's work: one estimate every four ticks at most (the monitor
    # is fed from the first tick; it estimates once active)
    assert estimates <= ticks / 4 + 1
