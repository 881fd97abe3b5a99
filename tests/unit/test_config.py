import subprocess
import sys

import msgspec
import pytest

from tvc.config import FaultActions, config_from_dict, load_config, settings
from tvc.errors import ConfigError
from tvc.faults import FaultAction, FaultKind, SetpointTimeoutAction


def test_default_config_carries_the_paper_tables(cfg):
    assert (cfg.geometry.base_radius_mm, cfg.geometry.platform_radius_mm) == (100.0, 60.0)
    assert (cfg.geometry.home_height_mm, cfg.geometry.revolute_height_mm) == (330.0, 10.0)
    assert cfg.platform.inertia_kgm2 == (3.2, 3.2, 1.54)
    assert (cfg.actuator.pid_p, cfg.actuator.pid_i, cfg.actuator.pid_d) == (60000.0, 40000.0, 15000.0)
    assert cfg.mavlink.connection.split(":")[1] == "127.0.0.1"
    assert all("127.0.0.1" in e for e in cfg.telemetry.zenoh_listen)


def test_config_is_frozen(cfg):
    with pytest.raises(AttributeError, match="immutable type: 'GeometryConfig'"):
        cfg.geometry.base_radius_mm = 1.0  # type: ignore[misc]


def test_fault_actions_are_one_enum_per_fault_kind(cfg):
    fa = cfg.control.fault_actions
    assert [f.name for f in msgspec.structs.fields(FaultActions)] == [k.value for k in FaultKind] + ["setpoint_timeout"]
    assert {k: fa.for_kind(k) for k in FaultKind}[FaultKind.ACTUATOR_FAULT] == FaultAction.DISABLE
    assert all(isinstance(fa.for_kind(k), FaultAction) for k in FaultKind)
    assert fa.setpoint_timeout == SetpointTimeoutAction.NEUTRAL
    assert cfg.to_dict()["control"]["fault_actions"]["sensor_jump"] == fa.sensor_jump.value


@pytest.mark.parametrize(
    "override,key,words",
    [
        ({"geometry": {"base_radius_mm": -5.0}}, "geometry.base_radius_mm", "[1.0, 2000.0]"),
        ({"geometry": {"base_radius_mm": "big"}}, "geometry.base_radius_mm", "must be a number"),
        ({"limits": {"stroke_min_mm": 350.0}}, "limits.stroke_min_mm", "below stroke_max_mm"),
        ({"limits": {"stroke_min_mm": 330.0}}, "limits.stroke_min_mm", "home leg length"),
        ({"limits": {"tilt_max_deg": float("nan")}}, "limits.tilt_max_deg", "outside the allowed range"),
        ({"actuator": {"buoyancy_mode": "magic"}}, "actuator.buoyancy_mode", "'fixed', 'displacement'"),
        ({"platform": {"thrust_sign": 0.5}}, "platform.thrust_sign", "must be -1"),
        ({"environment": {"gravity_direction": [0, 0, 0]}}, "environment.gravity_direction", "zero length"),
        ({"environment": {"gravity_direction": [0, 0]}}, "environment.gravity_direction", "list of 3 numbers"),
        ({"duct": {"aoa_deg": [0.0, 5.0, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0]}}, "duct.aoa_deg", "increase strictly"),
        ({"duct": {"lift_coefficient": [[0.0]]}}, "duct.lift_coefficient", "3 rows of 9"),
        ({"can": {"node_ids": [1, 1, 2]}}, "can.node_ids", "three different"),
        ({"mavlink": {"system_id": 0}}, "mavlink.system_id", "[1, 255]"),
        ({"telemetry": {"key_prefix": "auv/*"}}, "telemetry.key_prefix", "wildcards"),
        ({"geometry": {"base_radius": 100.0}}, "geometry.base_radius", "unknown key"),
        ({"gometry": {}}, "gometry", "unknown key"),
        ({"control": {"rate_hz": 5000.0}}, "control.rate_hz", "[10.0, 2000.0]"),
        ({"control": {"fault_retries": 2.5}}, "control.fault_retries", "must be an integer"),
        ({"control": {"actuator_watchdog_ms": 12}}, "control.actuator_watchdog_ms", "at least 15 ms (three periods"),
        ({"control": {"actuator_watchdog_ms": 70000}}, "control.actuator_watchdog_ms", "[0, 60000]"),
        ({"control": {"rate_hz": 50.0, "actuator_watchdog_ms": 25}}, "control.actuator_watchdog_ms", "at least 60 ms"),
        ({"control": {"startup_timeout_s": 0.0}}, "control.startup_timeout_s", "[0.1, 600.0]"),
        ({"control": {"fault_actions": {"silent": "neutral"}}}, "control.fault_actions.silent", "'hold', 'disable'"),
        (
            {"control": {"fault_actions": {"setpoint_timeout": "disable"}}},
            "control.fault_actions.setpoint_timeout",
            "'neutral', 'hold'",
        ),
        ({"control": {"fault_actions": {"gremlins": "hold"}}}, "control.fault_actions.gremlins", "unknown key"),
        ({"mavlink": {"connection": "serial:/dev/ttyS0"}}, "mavlink.connection", "expected udpin:HOST:PORT"),
        ({"mavlink": {"signing_required": True}}, "mavlink.signing_required", "needs signing_key_file"),
        ({"mavlink": {"mount_rpy_deg": [0.0, 0.0, 0.0]}}, "mavlink.mount_rpy_deg", "from aft"),
        ({"telemetry": {"zenoh_mode": "router"}}, "telemetry.zenoh_mode", "'peer', 'client'"),
        ({"telemetry": {"zenoh_commands": "yes"}}, "telemetry.zenoh_commands", "true or false"),
        ({"sim": {"physics_rate_hz": 500.0}}, "sim.physics_rate_hz", "[1000.0, 20000.0]"),
    ],
)
def test_bad_values_name_the_key_and_what_is_allowed(override, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=override)
    assert info.value.key == key
    assert words in str(info.value)


def test_an_empty_document_is_the_declared_defaults():
    assert msgspec.structs.replace(config_from_dict({}), source="") == msgspec.structs.replace(load_config(), source="")


def test_a_vehicle_file_states_only_what_differs(tmp_path):
    f = tmp_path / "vehicle.toml"
    f.write_text('[can]\nchannel = "can1"\n[control]\nrate_hz = 500.0\n')
    cfg = load_config(f)
    assert cfg.can.channel == "can1" and cfg.control.rate_hz == 500.0
    assert cfg.geometry.home_height_mm == 330.0
    assert str(f) in cfg.source


def test_invalid_toml_is_reported_with_the_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[geometry\nbase_radius_mm = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)


def test_check_config_exits_non_zero_and_names_the_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[limits]\ntilt_max_deg = 90.0\n")
    r = subprocess.run([sys.executable, "-m", "tvc", "check-config", str(f)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "limits.tilt_max_deg" in r.stderr and "90.0" in r.stderr and "[0.5, 45.0]" in r.stderr


def _override(key, value):
    *sections, name = key.split(".")
    over = {name: value}
    for section in reversed(sections):
        over = {section: over}
    return over


NUMBERS = [s for s in settings() if s.type in ("number", "integer")]


@pytest.mark.parametrize("s", NUMBERS, ids=lambda s: s.key)
def test_every_number_out_of_range_names_its_key_and_the_declared_range(s):
    width = s.hi - s.lo
    for beyond in (s.lo - max(1, width / 100), s.hi + max(1, width / 100)):
        value = int(beyond) if s.type == "integer" else beyond
        with pytest.raises(ConfigError) as info:
            load_config(overrides=_override(s.key, value))
        assert info.value.key == s.key
        rng = f"[{s.lo}, {s.hi}]" if s.type == "integer" else f"[{float(s.lo)}, {float(s.hi)}]"
        assert str(info.value) == f"{s.key}: {value!r} is outside the allowed range {rng}{' ' + s.unit if s.unit else ''}"


@pytest.mark.parametrize("s", settings(), ids=lambda s: s.key)
def test_every_key_of_the_wrong_type_names_its_key_and_what_it_allows(s):
    wrong = 7 if s.type in ("string", "choice") else "seven"
    with pytest.raises(ConfigError) as info:
        load_config(overrides=_override(s.key, wrong))
    assert info.value.key == s.key
    expected = f"{wrong!r} is not one of" if s.choices and isinstance(wrong, str) else f"must be {s.allowed}, found {wrong!r}"
    assert expected in str(info.value)


@pytest.mark.parametrize(
    "override,key,message",
    [
        (
            {"sim": {"mismatch": {"mass_scal": 1.0}}},
            "sim.mismatch.mass_scal",
            "unknown key (known keys here: mass_scale, inertia_scale, buoyancy_scale,",
        ),
        (
            {"sim": {"mismatch": {"force_bias_n": [0.0, 2000.0, 0.0]}}},
            "sim.mismatch.force_bias_n[1]",
            "2000.0 is outside the allowed range [-1000.0, 1000.0] N",
        ),
        (
            {"sim": {"mismatch": {"force_bias_n": [0.0, "x", 0.0]}}},
            "sim.mismatch.force_bias_n[1]",
            "must be a number in [-1000.0, 1000.0] N, found 'x'",
        ),
        ({"sim": {"mismatch": 3}}, "sim.mismatch", "must be a table, found int 3"),
        ({"control": {"fault_actions": []}}, "control.fault_actions", "must be a table, found list []"),
        (
            {"control": {"fault_actions": {"leg_friction": "ignore"}}},
            "control.fault_actions.leg_friction",
            "'ignore' is not one of 'hold', 'disable', 'report'",
        ),
        (
            {"duct": {"drag_coefficient": [[0.0] * 9, [0.0] * 9, [0.0] * 8 + [11.0]]}},
            "duct.drag_coefficient[2][8]",
            "11.0 is outside the allowed range [-10.0, 10.0]",
        ),
        ({"telemetry": {"zenoh_listen": ["tcp/127.0.0.1:0", 5]}}, "telemetry.zenoh_listen[1]", "must be a string, found 5"),
        ({"source": "mine"}, "source", "unknown key"),
    ],
)
def test_nested_sections_name_the_dotted_key(override, key, message):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=override)
    assert info.value.key == key
    assert message in str(info.value)


def test_a_vehicle_file_with_a_nested_section_lays_over_the_defaults(tmp_path):
    f = tmp_path / "vehicle.toml"
    f.write_text('[sim.mismatch]\nmass_scale = 1.2\n[control.fault_actions]\nduct_fouling = "hold"\n')
    cfg = load_config(f)
    assert cfg.sim.mismatch.mass_scale == 1.2 and cfg.sim.mismatch.inertia_scale == 1.0
    assert cfg.control.fault_actions.duct_fouling == FaultAction.HOLD and cfg.control.fault_actions.silent == FaultAction.HOLD
    assert cfg.sim.seed == 1 and cfg.control.kp == 3.0
