"""Configuration: one TOML file, loaded once into frozen, validated objects.

Every value is checked at load time against its type and range; an error names the key
(``section.key``), the value found and what is allowed. Nothing deeper in the code sees a raw dict.
Units are in the key names (``_mm``, ``_deg``, ``_n``, ``_hz``, ``_s``).
"""

from __future__ import annotations

import enum
import itertools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

from tvc.errors import ConfigError
from tvc.faults import LOAD_FAULTS, FaultAction, FaultKind, SetpointTimeoutAction

_PACKAGE_DIR = Path(__file__).resolve().parent


def data_path(name: str) -> Path:
    """A file of the project's ``config/`` folder, from a checkout or from an installed wheel."""
    for candidate in (_PACKAGE_DIR.parents[1] / "config" / name, _PACKAGE_DIR / "_config" / name):
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"packaged configuration file {name!r} not found")


def default_config_path() -> Path:
    return data_path("tvc.toml")


_REQUIRED = object()
_MOUNT_AFT_MAX_DEG = 45.0  # the thruster must push the vehicle roughly forward at neutral


class _Table:
    """Reads one TOML table, checking every key; unknown keys are errors."""

    def __init__(self, raw: Mapping[str, Any], path: str) -> None:
        if not isinstance(raw, Mapping):
            raise ConfigError(path, f"must be a table, found {type(raw).__name__} {raw!r}")
        self._raw = raw
        self._path = path
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self._path}.{name}" if self._path else name

    def _get(self, name: str, default: Any) -> Any:
        self._seen.add(name)
        if name in self._raw:
            return self._raw[name]
        if default is _REQUIRED:
            raise ConfigError(self.key(name), "is required")
        return default

    def number(self, name: str, lo: float, hi: float, default: Any = _REQUIRED, unit: str = "") -> float:
        value = self._get(name, default)
        return _check_number(self.key(name), value, lo, hi, unit)

    def integer(self, name: str, lo: int, hi: int, default: Any = _REQUIRED) -> int:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"must be an integer in [{lo}, {hi}], found {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(self.key(name), f"{value} is outside the allowed range [{lo}, {hi}]")
        return value

    def boolean(self, name: str, default: Any = _REQUIRED) -> bool:
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"must be true or false, found {value!r}")
        return value

    def string(self, name: str, default: Any = _REQUIRED, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name, default)
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"must be a string, found {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(name), f"{value!r} is not one of {', '.join(map(repr, choices))}")
        return value

    def vector(self, name: str, n: int, lo: float, hi: float, default: Any = _REQUIRED, unit: str = "") -> tuple[float, ...]:
        value = self._get(name, default)
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ConfigError(self.key(name), f"must be a list of {n} numbers, found {value!r}")
        return tuple(_check_number(f"{self.key(name)}[{i}]", v, lo, hi, unit) for i, v in enumerate(value))

    def vec3(self, name: str, lo: float, hi: float, default: Any = _REQUIRED, unit: str = "") -> tuple[float, float, float]:
        x, y, z = self.vector(name, 3, lo, hi, default, unit)
        return x, y, z

    def numbers(self, name: str, lo: float, hi: float, default: Any = _REQUIRED, min_len: int = 1) -> tuple[float, ...]:
        value = self._get(name, default)
        if not isinstance(value, (list, tuple)) or len(value) < min_len:
            raise ConfigError(self.key(name), f"must be a list of at least {min_len} numbers, found {value!r}")
        return tuple(_check_number(f"{self.key(name)}[{i}]", v, lo, hi, "") for i, v in enumerate(value))

    def matrix(
        self, name: str, rows: int, cols: int, lo: float, hi: float, default: Any = _REQUIRED
    ) -> tuple[tuple[float, ...], ...]:
        value = self._get(name, default)
        if not isinstance(value, (list, tuple)) or len(value) != rows:
            raise ConfigError(self.key(name), f"must be a list of {rows} rows of {cols} numbers, found {value!r}")
        out = []
        for r, row in enumerate(value):
            if not isinstance(row, (list, tuple)) or len(row) != cols:
                raise ConfigError(f"{self.key(name)}[{r}]", f"must be a list of {cols} numbers, found {row!r}")
            out.append(tuple(_check_number(f"{self.key(name)}[{r}][{c}]", v, lo, hi, "") for c, v in enumerate(row)))
        return tuple(out)

    def table(self, name: str) -> _Table:
        return _Table(self._get(name, _REQUIRED), self.key(name))

    def finish(self) -> None:
        unknown = sorted(set(self._raw) - self._seen)
        if unknown:
            known = ", ".join(sorted(self._seen))
            raise ConfigError(self.key(unknown[0]), f"unknown key (known keys here: {known})")


def _check_number(key: str, value: Any, lo: float, hi: float, unit: str) -> float:
    if value is None:
        raise ConfigError(key, "is required")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, f"must be a number in [{lo}, {hi}]{' ' + unit if unit else ''}, found {value!r}")
    value = float(value)
    if not math.isfinite(value) or not lo <= value <= hi:
        raise ConfigError(key, f"{value!r} is outside the allowed range [{lo}, {hi}]{' ' + unit if unit else ''}")
    return value


@dataclass(frozen=True)
class GeometryConfig:
    """Paper Table 1. The legs stand at azimuth -90°, 30°, 150° (mechanism.md)."""

    base_radius_mm: float
    platform_radius_mm: float
    home_height_mm: float
    revolute_height_mm: float


@dataclass(frozen=True)
class LimitsConfig:
    stroke_min_mm: float
    stroke_max_mm: float
    tilt_max_deg: float
    revolute_min_deg: float
    revolute_max_deg: float
    spherical_max_deg: float


@dataclass(frozen=True)
class EnvironmentConfig:
    gravity_direction: tuple[float, float, float]
    gravity_ms2: float
    water_density_kg_m3: float
    flow_speed_ms: float
    flow_direction: tuple[float, float, float]


@dataclass(frozen=True)
class PlatformConfig:
    weight_n: float
    cg_mm: float
    buoyancy_n: float
    cb_mm: float
    inertia_kgm2: tuple[float, float, float]
    thrust_n: float
    thrust_sign: float


@dataclass(frozen=True)
class ActuatorConfig:
    weight_n: float
    cg_fraction: float
    buoyancy_mode: str
    buoyancy_fixed_n: float
    cylinder_diameter_mm: float
    rod_diameter_mm: float
    cylinder_length_mm: float
    inertia_kgm2: tuple[float, float, float]
    moving_mass_kg: float
    pid_p: float
    pid_i: float
    pid_d: float


@dataclass(frozen=True)
class DuctConfig:
    """Lift, drag and pitch-moment coefficients over angle of attack (columns) and flow speed (rows)."""

    reference_area_m2: float
    reference_length_m: float
    center_of_pressure_mm: float
    aoa_deg: tuple[float, ...]
    speed_ms: tuple[float, ...]
    lift_coefficient: tuple[tuple[float, ...], ...]
    drag_coefficient: tuple[tuple[float, ...], ...]
    moment_coefficient: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class CanConfig:
    interface: str
    channel: str
    bitrate: int
    node_ids: tuple[int, int, int]


@dataclass(frozen=True)
class MismatchConfig:
    """firmware_sim: how the simulated plant differs from the model the driver is configured with (all 1 / 0: it does not)."""

    mass_scale: float  # platform and actuator weights (and masses), the actuators' translating mass
    inertia_scale: float  # platform and actuator inertias
    buoyancy_scale: float  # platform and actuator buoyancy
    duct_lift_scale: float
    duct_drag_scale: float
    duct_moment_scale: float
    force_bias_n: tuple[float, float, float]  # added to each actuator's reported force
    force_noise_n: float  # RMS noise on the reported force


@dataclass(frozen=True)
class SimConfig:
    """firmware_sim: the simulated actuators' firmware, sensors and plant."""

    physics_rate_hz: float
    model_refresh_hz: float
    force_limit_n: float
    max_velocity_mm_s: float
    watchdog_timeout_ms: int
    watchdog_action: str
    feedback_rate_hz: float
    heartbeat_rate_hz: float
    sensor_resolution_mm: float
    sensor_noise_mm: float
    sensor_bias_mm: tuple[float, float, float]
    sensor_rate_hz: float
    sensor_latency_ms: float
    boot_time_s: float
    end_stop_margin_mm: float
    seed: int
    mismatch: MismatchConfig


@dataclass(frozen=True)
class FaultActions:
    """What the supervisor does for each fault kind (one field per ``FaultKind``, same name as its value)."""

    silent: FaultAction
    actuator_fault: FaultAction
    out_of_stroke: FaultAction
    sensor_jump: FaultAction
    sensor_stuck: FaultAction
    leg_tracking: FaultAction
    fk_failure: FaultAction
    bus_error: FaultAction
    duct_fouling: FaultAction  # the load faults: also ``report`` (the default)
    leg_friction: FaultAction
    setpoint_timeout: SetpointTimeoutAction

    def for_kind(self, kind: FaultKind) -> FaultAction:
        action: FaultAction = getattr(self, kind.value)
        return action


@dataclass(frozen=True)
class ControlConfig:
    rate_hz: float
    setpoint_timeout_s: float
    tilt_rate_max_deg_s: float
    tilt_accel_max_deg_s2: float
    leg_speed_max_mm_s: float
    stroke_margin_mm: float
    kp: float
    ki: float
    kd: float
    derivative_filter_hz: float
    correction_max_deg: float
    feedback_timeout_s: float
    heartbeat_timeout_s: float
    enable_timeout_s: float
    startup_timeout_s: float
    max_leg_jump_mm: float
    stuck_time_s: float
    stuck_error_mm: float
    tracking_error_mm: float
    tracking_time_s: float
    fault_retry_s: float
    fault_retries: int
    stop_timeout_s: float
    load_feedforward: bool
    feedforward_lead_s: float
    feedforward_offset_max_mm: float
    feedforward_step_max_mm: float
    fault_actions: FaultActions
    load_monitor: bool = True
    fouling_tolerance_n: float = 10.0
    # the actuators' command watchdog, set before each ENABLE (0, the default: the firmware's own): a stalled
    # driver's actuators hold their lengths after this, instead of running on to a target that led the trajectory
    actuator_watchdog_ms: int = 0


@dataclass(frozen=True)
class MavlinkConfig:
    enabled: bool
    connection: str
    system_id: int
    component_id: int
    status_rate_hz: float
    heartbeat_rate_hz: float
    mount_rpy_deg: tuple[float, float, float]
    signing_key_file: str
    signing_required: bool
    state_dir: str
    load_findings_block_arming: bool = False  # a reported load finding sets MOTOR_ERROR (ArduPilot refuses arming)


@dataclass(frozen=True)
class TelemetryConfig:
    key_prefix: str
    state_rate_hz: float
    zenoh_enabled: bool
    zenoh_mode: str
    zenoh_connect: tuple[str, ...]
    zenoh_listen: tuple[str, ...]
    zenoh_config_file: str
    zenoh_commands: bool
    record: bool
    record_dir: str
    record_can: bool
    rotate_size_mb: float
    rotate_duration_s: float
    queue_size: int
    foxglove: str = ""  # HOST:PORT of the live view (Foxglove WebSocket); "" = off
    foxglove_backlog: int = 256


@dataclass(frozen=True)
class Config:
    geometry: GeometryConfig
    limits: LimitsConfig
    environment: EnvironmentConfig
    platform: PlatformConfig
    actuator: ActuatorConfig
    duct: DuctConfig
    can: CanConfig
    sim: SimConfig
    control: ControlConfig
    mavlink: MavlinkConfig
    telemetry: TelemetryConfig
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        """The effective configuration as plain data (what ``tvc check-config`` prints)."""
        return _as_dict(self)


def _as_dict(obj: Any) -> Any:
    if is_dataclass(obj):
        return {f.name: _as_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return [_as_dict(v) for v in obj]
    if isinstance(obj, enum.Enum):
        return obj.value
    return obj


def _unit(vec: tuple[float, ...], key: str) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in vec))
    if norm < 1e-9:
        raise ConfigError(key, f"{list(vec)} has zero length; give a direction")
    return (vec[0] / norm, vec[1] / norm, vec[2] / norm)


def _geometry(t: _Table) -> GeometryConfig:
    g = GeometryConfig(
        base_radius_mm=t.number("base_radius_mm", 1.0, 2000.0, unit="mm"),
        platform_radius_mm=t.number("platform_radius_mm", 1.0, 2000.0, unit="mm"),
        home_height_mm=t.number("home_height_mm", 1.0, 5000.0, unit="mm"),
        revolute_height_mm=t.number("revolute_height_mm", 0.0, 1000.0, unit="mm"),
    )
    t.finish()
    if g.revolute_height_mm >= g.home_height_mm:
        raise ConfigError(t.key("revolute_height_mm"), f"{g.revolute_height_mm} must be below home_height_mm {g.home_height_mm}")
    return g


def _limits(t: _Table) -> LimitsConfig:
    lim = LimitsConfig(
        stroke_min_mm=t.number("stroke_min_mm", 1.0, 5000.0, unit="mm"),
        stroke_max_mm=t.number("stroke_max_mm", 1.0, 5000.0, unit="mm"),
        tilt_max_deg=t.number("tilt_max_deg", 0.5, 45.0, unit="deg"),
        revolute_min_deg=t.number("revolute_min_deg", 1.0, 179.0, unit="deg"),
        revolute_max_deg=t.number("revolute_max_deg", 1.0, 179.0, unit="deg"),
        spherical_max_deg=t.number("spherical_max_deg", 1.0, 90.0, unit="deg"),
    )
    t.finish()
    if lim.stroke_min_mm >= lim.stroke_max_mm:
        raise ConfigError(t.key("stroke_min_mm"), f"{lim.stroke_min_mm} must be below stroke_max_mm {lim.stroke_max_mm}")
    if lim.revolute_min_deg >= lim.revolute_max_deg:
        raise ConfigError(
            t.key("revolute_min_deg"), f"{lim.revolute_min_deg} must be below revolute_max_deg {lim.revolute_max_deg}"
        )
    return lim


def _environment(t: _Table) -> EnvironmentConfig:
    env = EnvironmentConfig(
        gravity_direction=_unit(t.vector("gravity_direction", 3, -1e3, 1e3), t.key("gravity_direction")),
        gravity_ms2=t.number("gravity_ms2", 0.0, 20.0, unit="m/s²"),
        water_density_kg_m3=t.number("water_density_kg_m3", 0.0, 2000.0, unit="kg/m³"),
        flow_speed_ms=t.number("flow_speed_ms", 0.0, 10.0, unit="m/s"),
        flow_direction=_unit(t.vector("flow_direction", 3, -1e3, 1e3), t.key("flow_direction")),
    )
    t.finish()
    return env


def _platform(t: _Table) -> PlatformConfig:
    p = PlatformConfig(
        weight_n=t.number("weight_n", 0.0, 1e4, unit="N"),
        cg_mm=t.number("cg_mm", -1000.0, 1000.0, unit="mm"),
        buoyancy_n=t.number("buoyancy_n", 0.0, 1e4, unit="N"),
        cb_mm=t.number("cb_mm", -1000.0, 1000.0, unit="mm"),
        inertia_kgm2=t.vec3("inertia_kgm2", 1e-6, 1e3, unit="kg·m²"),
        thrust_n=t.number("thrust_n", 0.0, 1e4, unit="N"),
        thrust_sign=t.number("thrust_sign", -1.0, 1.0),
    )
    t.finish()
    if p.thrust_sign not in (-1.0, 1.0):
        raise ConfigError(t.key("thrust_sign"), f"{p.thrust_sign} must be -1 (thrust pushes the platform towards the base) or 1")
    return p


def _actuator(t: _Table) -> ActuatorConfig:
    a = ActuatorConfig(
        weight_n=t.number("weight_n", 0.0, 1e4, unit="N"),
        cg_fraction=t.number("cg_fraction", 0.0, 1.0),
        buoyancy_mode=t.string("buoyancy_mode", choices=("fixed", "displacement")),
        buoyancy_fixed_n=t.number("buoyancy_fixed_n", 0.0, 1e4, unit="N"),
        cylinder_diameter_mm=t.number("cylinder_diameter_mm", 0.0, 1000.0, unit="mm"),
        rod_diameter_mm=t.number("rod_diameter_mm", 0.0, 1000.0, unit="mm"),
        cylinder_length_mm=t.number("cylinder_length_mm", 0.0, 5000.0, unit="mm"),
        inertia_kgm2=t.vec3("inertia_kgm2", 0.0, 1e3, unit="kg·m²"),
        moving_mass_kg=t.number("moving_mass_kg", 0.0, 100.0, unit="kg"),
        pid_p=t.number("pid_p", 0.0, 1e9, unit="N/m"),
        pid_i=t.number("pid_i", 0.0, 1e9, unit="N/(m·s)"),
        pid_d=t.number("pid_d", 0.0, 1e9, unit="N·s/m"),
    )
    t.finish()
    return a


def _duct(t: _Table) -> DuctConfig:
    aoa = t.numbers("aoa_deg", 0.0, 90.0, min_len=2)
    speed = t.numbers("speed_ms", 0.0, 20.0, min_len=1)
    for key, axis in (("aoa_deg", aoa), ("speed_ms", speed)):
        if any(b <= a for a, b in itertools.pairwise(axis)):
            raise ConfigError(t.key(key), f"{list(axis)} must increase strictly")
    rows, cols = len(speed), len(aoa)
    d = DuctConfig(
        reference_area_m2=t.number("reference_area_m2", 0.0, 100.0, unit="m²"),
        reference_length_m=t.number("reference_length_m", 0.0, 100.0, unit="m"),
        center_of_pressure_mm=t.number("center_of_pressure_mm", -2000.0, 2000.0, unit="mm"),
        aoa_deg=aoa,
        speed_ms=speed,
        lift_coefficient=t.matrix("lift_coefficient", rows, cols, -10.0, 10.0),
        drag_coefficient=t.matrix("drag_coefficient", rows, cols, -10.0, 10.0),
        moment_coefficient=t.matrix("moment_coefficient", rows, cols, -10.0, 10.0),
    )
    t.finish()
    return d


def _can(t: _Table) -> CanConfig:
    ids = t.vector("node_ids", 3, 1, 63)
    c = CanConfig(
        interface=t.string("interface", choices=("socketcan", "virtual")),
        channel=t.string("channel"),
        bitrate=t.integer("bitrate", 10_000, 1_000_000),
        node_ids=(int(ids[0]), int(ids[1]), int(ids[2])),
    )
    t.finish()
    if any(not float(i).is_integer() for i in ids) or len(set(c.node_ids)) != 3:
        raise ConfigError(t.key("node_ids"), f"{list(ids)} must be three different integers in [1, 63]")
    return c


def _mismatch(t: _Table) -> MismatchConfig:
    m = MismatchConfig(
        mass_scale=t.number("mass_scale", 0.1, 10.0),
        inertia_scale=t.number("inertia_scale", 0.1, 10.0),
        buoyancy_scale=t.number("buoyancy_scale", 0.0, 10.0),
        duct_lift_scale=t.number("duct_lift_scale", 0.0, 10.0),
        duct_drag_scale=t.number("duct_drag_scale", 0.0, 10.0),
        duct_moment_scale=t.number("duct_moment_scale", 0.0, 10.0),
        force_bias_n=t.vec3("force_bias_n", -1000.0, 1000.0, unit="N"),
        force_noise_n=t.number("force_noise_n", 0.0, 1000.0, unit="N"),
    )
    t.finish()
    return m


def _sim(t: _Table) -> SimConfig:
    c = SimConfig(
        physics_rate_hz=t.number("physics_rate_hz", 1000.0, 20000.0, unit="Hz"),
        model_refresh_hz=t.number("model_refresh_hz", 1.0, 20000.0, unit="Hz"),
        force_limit_n=t.number("force_limit_n", 1.0, 1e5, unit="N"),
        max_velocity_mm_s=t.number("max_velocity_mm_s", 1.0, 10000.0, unit="mm/s"),
        watchdog_timeout_ms=t.integer("watchdog_timeout_ms", 10, 60000),
        watchdog_action=t.string("watchdog_action", choices=("hold", "brake")),
        feedback_rate_hz=t.number("feedback_rate_hz", 1.0, 2000.0, unit="Hz"),
        heartbeat_rate_hz=t.number("heartbeat_rate_hz", 0.5, 100.0, unit="Hz"),
        sensor_resolution_mm=t.number("sensor_resolution_mm", 0.0, 1.0, unit="mm"),
        sensor_noise_mm=t.number("sensor_noise_mm", 0.0, 10.0, unit="mm"),
        sensor_bias_mm=t.vec3("sensor_bias_mm", -10.0, 10.0, unit="mm"),
        sensor_rate_hz=t.number("sensor_rate_hz", 1.0, 20000.0, unit="Hz"),
        sensor_latency_ms=t.number("sensor_latency_ms", 0.0, 100.0, unit="ms"),
        boot_time_s=t.number("boot_time_s", 0.0, 60.0, unit="s"),
        end_stop_margin_mm=t.number("end_stop_margin_mm", 0.0, 100.0, unit="mm"),
        seed=t.integer("seed", 0, 2**31 - 1),
        mismatch=_mismatch(t.table("mismatch")),
    )
    t.finish()
    if c.model_refresh_hz > c.physics_rate_hz:
        raise ConfigError(t.key("model_refresh_hz"), f"{c.model_refresh_hz} must not exceed physics_rate_hz {c.physics_rate_hz}")
    return c


def _fault_actions(t: _Table) -> FaultActions:
    """``report`` only for the load faults: the actuators' and sensors' faults must act (hold or disable)."""
    acting = tuple(a.value for a in FaultAction if a != FaultAction.REPORT)
    every = tuple(a.value for a in FaultAction)
    fa = FaultActions(
        **{
            kind.value: FaultAction(
                t.string(kind.value, FaultAction.REPORT.value, every)
                if kind in LOAD_FAULTS
                else t.string(kind.value, choices=acting)
            )
            for kind in FaultKind
        },
        setpoint_timeout=SetpointTimeoutAction(
            t.string("setpoint_timeout", choices=tuple(a.value for a in SetpointTimeoutAction))
        ),
    )
    t.finish()
    return fa


def _control(t: _Table) -> ControlConfig:
    c = ControlConfig(
        rate_hz=t.number("rate_hz", 10.0, 2000.0, unit="Hz"),
        setpoint_timeout_s=t.number("setpoint_timeout_s", 0.05, 60.0, unit="s"),
        tilt_rate_max_deg_s=t.number("tilt_rate_max_deg_s", 1.0, 1000.0, unit="deg/s"),
        tilt_accel_max_deg_s2=t.number("tilt_accel_max_deg_s2", 1.0, 100000.0, unit="deg/s²"),
        leg_speed_max_mm_s=t.number("leg_speed_max_mm_s", 1.0, 10000.0, unit="mm/s"),
        stroke_margin_mm=t.number("stroke_margin_mm", 0.0, 50.0, unit="mm"),
        kp=t.number("kp", 0.0, 100.0),
        ki=t.number("ki", 0.0, 1000.0, unit="1/s"),
        kd=t.number("kd", 0.0, 10.0, unit="s"),
        derivative_filter_hz=t.number("derivative_filter_hz", 0.1, 1000.0, unit="Hz"),
        correction_max_deg=t.number("correction_max_deg", 0.0, 20.0, unit="deg"),
        feedback_timeout_s=t.number("feedback_timeout_s", 0.001, 10.0, unit="s"),
        heartbeat_timeout_s=t.number("heartbeat_timeout_s", 0.01, 60.0, unit="s"),
        enable_timeout_s=t.number("enable_timeout_s", 0.01, 60.0, unit="s"),
        startup_timeout_s=t.number("startup_timeout_s", 0.1, 600.0, unit="s"),
        max_leg_jump_mm=t.number("max_leg_jump_mm", 0.01, 100.0, unit="mm"),
        stuck_time_s=t.number("stuck_time_s", 0.01, 60.0, unit="s"),
        stuck_error_mm=t.number("stuck_error_mm", 0.01, 100.0, unit="mm"),
        tracking_error_mm=t.number("tracking_error_mm", 0.5, 100.0, unit="mm"),
        tracking_time_s=t.number("tracking_time_s", 0.05, 60.0, unit="s"),
        fault_retry_s=t.number("fault_retry_s", 0.1, 600.0, unit="s"),
        fault_retries=t.integer("fault_retries", 0, 1000),
        stop_timeout_s=t.number("stop_timeout_s", 0.1, 60.0, unit="s"),
        load_feedforward=t.boolean("load_feedforward"),
        feedforward_lead_s=t.number("feedforward_lead_s", 0.0, 0.1, unit="s"),
        feedforward_offset_max_mm=t.number("feedforward_offset_max_mm", 0.0, 100.0, unit="mm"),
        feedforward_step_max_mm=t.number("feedforward_step_max_mm", 0.0, 100.0, unit="mm"),
        fault_actions=_fault_actions(t.table("fault_actions")),
        load_monitor=t.boolean("load_monitor", True),
        fouling_tolerance_n=t.number("fouling_tolerance_n", 1.0, 500.0, 10.0, unit="N"),
        actuator_watchdog_ms=t.integer("actuator_watchdog_ms", 0, 60000, 0),
    )
    period_ms = 1000.0 / c.rate_hz
    if 0 < c.actuator_watchdog_ms < max(10.0, 3 * period_ms):
        raise ConfigError(
            t.key("actuator_watchdog_ms"),
            f"{c.actuator_watchdog_ms} ms trips on late ticks: 0 (the firmware's own) or at least "
            f"{max(10.0, 3 * period_ms):g} ms (three periods at rate_hz {c.rate_hz:g}, the firmware's 10 ms at least)",
        )
    t.finish()
    return c


def _mavlink(t: _Table) -> MavlinkConfig:
    m = MavlinkConfig(
        enabled=t.boolean("enabled"),
        connection=t.string("connection"),
        system_id=t.integer("system_id", 1, 255),
        component_id=t.integer("component_id", 1, 255),
        status_rate_hz=t.number("status_rate_hz", 1.0, 50.0, unit="Hz"),
        heartbeat_rate_hz=t.number("heartbeat_rate_hz", 0.2, 10.0, unit="Hz"),
        mount_rpy_deg=t.vec3("mount_rpy_deg", -180.0, 180.0, unit="deg"),
        signing_key_file=t.string("signing_key_file"),
        signing_required=t.boolean("signing_required"),
        state_dir=t.string("state_dir"),
        load_findings_block_arming=t.boolean("load_findings_block_arming", False),
    )
    t.finish()
    if m.signing_required and not m.signing_key_file:
        raise ConfigError(t.key("signing_required"), "true needs signing_key_file (a file with the 32-byte key in hex)")
    r, p, y = (math.radians(a) for a in m.mount_rpy_deg)
    aft = -(math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r))  # base z · body −x
    if aft < math.cos(math.radians(_MOUNT_AFT_MAX_DEG)):
        raise ConfigError(
            t.key("mount_rpy_deg"),
            f"{list(m.mount_rpy_deg)} points the propeller axis (base z) "
            f"{math.degrees(math.acos(max(-1.0, min(1.0, aft)))):.0f}° from aft; "
            f"it must be within {_MOUNT_AFT_MAX_DEG:g}° (e.g. [0, -90, 0])",
        )
    scheme = m.connection.split(":", 1)[0]
    if scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin") and not m.connection.startswith("/dev/"):
        raise ConfigError(
            t.key("connection"),
            f"{m.connection!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device /dev/...[,BAUD]",
        )
    return m


def _endpoints(t: _Table, name: str) -> tuple[str, ...]:
    value = t._get(name, _REQUIRED)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(t.key(name), f"must be a list of endpoint strings like 'tcp/127.0.0.1:7447', found {value!r}")
    return tuple(value)


def host_port(text: str, key: str) -> tuple[str, int]:
    """``HOST:PORT`` (an IPv6 host in brackets) → (host, port); port 0 lets the system choose one."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not (port.isascii() and port.isdigit()) or int(port) > 65535:
        raise ConfigError(key, f"{text!r} is not HOST:PORT, e.g. 127.0.0.1:8765")
    return host, int(port)


def _telemetry(t: _Table) -> TelemetryConfig:
    tel = TelemetryConfig(
        key_prefix=t.string("key_prefix"),
        state_rate_hz=t.number("state_rate_hz", 0.5, 1000.0, unit="Hz"),
        zenoh_enabled=t.boolean("zenoh_enabled"),
        zenoh_mode=t.string("zenoh_mode", choices=("peer", "client")),
        zenoh_connect=_endpoints(t, "zenoh_connect"),
        zenoh_listen=_endpoints(t, "zenoh_listen"),
        zenoh_config_file=t.string("zenoh_config_file"),
        zenoh_commands=t.boolean("zenoh_commands"),
        record=t.boolean("record"),
        record_dir=t.string("record_dir"),
        record_can=t.boolean("record_can"),
        rotate_size_mb=t.number("rotate_size_mb", 0.01, 100000.0, unit="MB"),
        rotate_duration_s=t.number("rotate_duration_s", 1.0, 86400.0, unit="s"),
        queue_size=t.integer("queue_size", 10, 1_000_000),
        foxglove=t.string("foxglove", ""),
        foxglove_backlog=t.integer("foxglove_backlog", 16, 100_000, 256),
    )
    t.finish()
    if tel.foxglove:
        host_port(tel.foxglove, t.key("foxglove"))
    prefix = tel.key_prefix
    if not prefix or prefix.startswith("/") or prefix.endswith("/") or any(c in prefix for c in "*$?#"):
        raise ConfigError(t.key("key_prefix"), f"{prefix!r} is not a Zenoh key expression without wildcards")
    return tel


def config_from_dict(raw: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Validate a complete parsed document (every key present)."""
    top = _Table(raw, "")
    cfg = Config(
        geometry=_geometry(top.table("geometry")),
        limits=_limits(top.table("limits")),
        environment=_environment(top.table("environment")),
        platform=_platform(top.table("platform")),
        actuator=_actuator(top.table("actuator")),
        duct=_duct(top.table("duct")),
        can=_can(top.table("can")),
        sim=_sim(top.table("sim")),
        control=_control(top.table("control")),
        mavlink=_mavlink(top.table("mavlink")),
        telemetry=_telemetry(top.table("telemetry")),
        source=source,
    )
    top.finish()
    _check_home(cfg)
    return cfg


def _check_home(cfg: Config) -> None:
    g, lim = cfg.geometry, cfg.limits
    home_mm = math.hypot(g.base_radius_mm - g.platform_radius_mm, g.home_height_mm - g.revolute_height_mm)
    if not lim.stroke_min_mm <= home_mm <= lim.stroke_max_mm:
        raise ConfigError(
            "limits.stroke_min_mm",
            f"the home leg length {home_mm:.3f} mm must lie inside the stroke [{lim.stroke_min_mm}, {lim.stroke_max_mm}] mm",
        )


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read the file: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"is not valid TOML: {exc}") from exc


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` laid on ``base``: tables merge key by key, every other value replaces."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """The packaged ``config/tvc.toml``, with the file at ``path`` and then ``overrides`` laid over it.

    A vehicle's file states only what differs from the default; a key the default does not know is an
    error, so a typo never passes silently.
    """
    default = default_config_path()
    raw = _read_toml(default)
    sources = [str(default)]
    if path is not None and Path(path).resolve() != default:
        raw = merge(raw, _read_toml(Path(path)))
        sources.append(str(path))
    if overrides:
        raw = merge(raw, overrides)
        sources.append("<overrides>")
    return config_from_dict(raw, source=" + ".join(sources))
