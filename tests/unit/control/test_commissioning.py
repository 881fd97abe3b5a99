"""Issue 25.3: a residual map recorded at commissioning is the load monitor's reference (virtual time, ``Driver.step``).

Commissioned in the rig (the sweep ``tvc commission`` flies, ±9° here, with issue 16.2's wrong model), written to
its file and read back as the service reads it, the map finds a rope that was caught before the service started;
without it the online map learns the rope as that pose's normal. The file names the field that differs from the
configuration, or the one that is bad.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

from firmware_sim.plant import ExtraLoads
from tests.support.response import duct_rig, mismatch
from tvc.config import load_config
from tvc.control.fouling import REFERENCE_WEIGHT, DetectorSettings, ResidualMap, monitor_settings
from tvc.control.status import FaultRaised
from tvc.faults import FaultKind
from tvc.io import residual_file
from tvc.tools.commission import FlightLog, SweepSource, outcome

pytestmark = pytest.mark.parallel

LOAD_KINDS = (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)
SIM = mismatch(1.0)  # the plant heavier, the duct's coefficients 30 % off, a force bias, 2 N RMS noise


def _cfg(tmp_path):
    return load_config(
        overrides={"environment": {"flow_speed_ms": 2.5}, "actuator": {"buoyancy_mode": "displacement"},
                   "mavlink": {"state_dir": str(tmp_path)}, "sim": SIM}
    )  # fmt: skip


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    """The sweep flown in the rig, its map written as ``tvc commission`` writes it: (path, config, outcome)."""
    tmp = tmp_path_factory.mktemp("state")
    source = SweepSource(reach_deg=9.0, step_deg=3.0, speed_deg_s=12.0, passes=1, hold_s=1.0)
    rig = duct_rig(monitor=True, sim=SIM, mavlink={"state_dir": str(tmp)}).active()
    flight = FlightLog()
    rig.run(source.duration_s, setpoint=lambda t: source.at(t, 0))
    flight.estimates = len(rig.loads)
    flight.findings = {f.kind.value for r in rig.loads for f in r.findings}
    out = outcome(rig.cfg, rig.monitor.detector.map.export(), flight, source, True, source.duration_s)
    return residual_file.reference_path(rig.cfg), rig.cfg, out


def _started_with_a_rope(cfg, lateral_n, reference):
    """A new service (rig) with the rope already caught, the reference loaded or not; it holds neutral for 1 s, then
    sweeps α ±6° for 1.5 s: (the first load finding's kind, seconds from the service's activation), the records."""
    rig = duct_rig(monitor=True, sim=SIM)
    if reference is not None:
        rig.monitor.detector.map.load(reference, REFERENCE_WEIGHT)
    rig.sim.set_extra_loads(ExtraLoads(lateral_n=lateral_n))
    rig.active()
    t0 = rig.now_ns
    found = None
    for _ in range(round(2.5 * 200)):
        t = (rig.now_ns - t0) / 1e9
        out = rig.tick(rig.angle(0.0 if t < 1.0 else 6.0 * math.sin(2 * math.pi * 0.4 * (t - 1.0)), 0.0))
        hits = [
            e for e in out.events if isinstance(e, FaultRaised) and e.kind in (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)
        ]
        if hits and found is None:
            found = (hits[0].kind, (rig.now_ns - t0) / 1e9)
    return found, rig.loads


def test_commissioning_writes_the_map_with_the_configuration_it_was_made_with(commissioned):
    path, cfg, out = commissioned
    assert out.written and not out.findings and out.reason == "", out
    record = residual_file.read(path)
    assert record.format == residual_file.FORMAT and record.config_hash == out.config_hash
    keys = {f.key for f in record.fields}
    assert {"geometry.base_radius_mm", "platform.thrust_n", "duct.lift_coefficient", "detector.window_s"} <= keys
    assert record.commissioning.nodes_frozen == out.nodes_frozen >= 25  # ±9° at 3°: 7 × 7 nodes, the edges half-learned
    assert residual_file.check(record, cfg, monitor_settings(cfg)) == out.nodes_frozen


@pytest.mark.parametrize("lateral_n", [(25.0, 0.0), (-17.7, -17.7)])
def test_a_rope_caught_before_the_start_is_found_within_1_s_with_the_commissioned_map(commissioned, lateral_n, capsys):
    _, cfg, _ = commissioned
    reference, report = residual_file.load_reference(cfg, monitor_settings(cfg))
    assert report.status == "loaded" and reference is not None, report
    found, _ = _started_with_a_rope(cfg, lateral_n, reference)
    without, loads = _started_with_a_rope(cfg, lateral_n, None)
    with capsys.disabled():
        print(f"\n[report] 25 N rope caught before the start, {lateral_n}: found {found} with the commissioned map; "
              f"without it {without} (largest duct statistic {max(r.duct_score for r in loads):.1f})")  # fmt: skip
    assert found is not None and found[0] == FaultKind.DUCT_FOULING and found[1] <= 1.0, found
    assert without is None  # the online map takes the rope for that pose's normal: what commissioning is for


def test_the_commissioned_map_raises_nothing_in_clean_flight(commissioned):
    _, cfg, _ = commissioned
    reference, _ = residual_file.load_reference(cfg, monitor_settings(cfg))
    rig = duct_rig(monitor=True, sim=SIM)
    assert rig.monitor.detector.map.load(reference, REFERENCE_WEIGHT) >= 25
    rig.active()
    t0 = rig.now_ns
    rig.run(10.0, setpoint=lambda t: rig.angle(7 * math.cos(0.8 * (t - t0 / 1e9)), 7 * math.sin(0.8 * (t - t0 / 1e9))))
    assert not any(r.findings for r in rig.loads)
    assert max(r.duct_score for r in rig.loads) < 0.3 * rig.loads[0].threshold


def test_frozen_nodes_learn_nothing_more_and_the_others_still_learn():
    s = DetectorSettings()
    m = ResidualMap(s)
    m.learn((0.0, 0.0), (5.0, -3.0))
    ref = ResidualMap(s)
    assert ref.load(m.export(), 0.5) == 1  # the node at neutral took weight 1
    for _ in range(50):
        ref.learn((0.0, 0.0), (30.0, 30.0))  # a rope at neutral: the reference there does not follow it
        ref.learn((math.radians(12.0), 0.0), (7.0, 0.0))
    learned, _ = ref.lookup(np.array([[0.0, 0.0], [math.radians(12.0), 0.0]]))
    assert learned[0].tolist() == [5.0, -3.0]
    assert learned[1].tolist() == pytest.approx([7.0, 0.0])


def _written(tmp_path, cfg=None):
    cfg = cfg or _cfg(tmp_path)
    s = monitor_settings(cfg)
    m = ResidualMap(s)
    m.learn((0.0, 0.0), (5.0, -3.0))
    state = m.export()
    state = dataclasses.replace(state, weight=tuple(50.0 if w > 0 else 0.0 for w in state.weight))
    info = residual_file.Commissioning("2026-12-22T10:00:00+00:00", "test", True, 1.0, 1, 1, 1)
    path = residual_file.reference_path(cfg)
    residual_file.write(path, residual_file.make(cfg, s, state, info))
    return cfg, path


def test_a_file_for_another_configuration_is_rejected_naming_the_field(tmp_path):
    cfg, _ = _written(tmp_path)
    assert residual_file.load_reference(cfg, monitor_settings(cfg))[1].status == "loaded"
    other = load_config(overrides={"environment": {"flow_speed_ms": 2.5}, "actuator": {"buoyancy_mode": "displacement"},
                                   "mavlink": {"state_dir": str(tmp_path)}, "platform": {"thrust_n": 180.0}})  # fmt: skip
    state, report = residual_file.load_reference(other, monitor_settings(other))
    assert state is None and report.status == "rejected" and report.field == "platform.thrust_n", report
    assert "200.0 in the file, 180.0 in the configuration" in report.detail
    tighter = dataclasses.replace(monitor_settings(cfg), tolerance_n=8.0)
    state, report = residual_file.load_reference(cfg, tighter)
    assert state is None and report.field == "detector.tolerance_n", report


def test_a_bad_or_edited_file_is_rejected_naming_the_field(tmp_path):
    cfg, path = _written(tmp_path)
    s = monitor_settings(cfg)
    data = json.loads(path.read_text())
    data["map"]["weight"][0] = "heavy"
    path.write_text(json.dumps(data))
    assert residual_file.load_reference(cfg, s)[1].field == "$.map.weight[0]"
    data["map"]["weight"][0] = 0.0
    data["map"]["mean_i_n"] = data["map"]["mean_i_n"][:-1]
    path.write_text(json.dumps(data))
    report = residual_file.load_reference(cfg, s)[1]
    assert report.field == "map" and "map.mean_i_n: 289 finite numbers expected, got 288" in report.detail, report
    cfg, path = _written(tmp_path)
    data = json.loads(path.read_text())
    next(f for f in data["fields"] if f["key"] == "platform.thrust_n")["value"] = "180.0"  # edited to fit a config
    path.write_text(json.dumps(data))
    assert residual_file.load_reference(cfg, s)[1].field == "config_hash"
    path.write_text("{not json")
    report = residual_file.load_reference(cfg, s)[1]
    assert report.status == "rejected" and report.field == "file" and "not JSON" in report.detail
    path.unlink()
    assert residual_file.load_reference(cfg, s)[1].status == "absent"


def test_a_finding_during_the_flight_writes_no_file_unless_accepted(tmp_path):
    cfg = _cfg(tmp_path)
    m = ResidualMap(monitor_settings(cfg))
    for _ in range(20):
        m.learn((0.0, 0.0), (5.0, -3.0))
    flight = FlightLog()
    flight.estimates, flight.findings = 500, {"leg_friction (leg 1)"}
    source = SweepSource(reach_deg=3.0, passes=1)
    out = outcome(cfg, m.export(), flight, source, True, 7.0)
    assert not out.written and "leg_friction (leg 1)" in out.reason and out.findings == ("leg_friction (leg 1)",)
    assert not residual_file.reference_path(cfg).exists()
    out = outcome(cfg, m.export(), flight, source, True, 7.0, accept_findings=True)
    assert out.written and out.findings == ("leg_friction (leg 1)",) and out.nodes_frozen == 1
    assert residual_file.load_reference(cfg, monitor_settings(cfg))[1].status == "loaded"
    out = outcome(cfg, ResidualMap(monitor_settings(cfg)).export(), FlightLog(), source, True, 7.0)
    assert not out.written and "learned no pose" in out.reason
