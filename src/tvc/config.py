"""Configuration: every setting declared once, loaded once into frozen, validated objects.

Each key is one line of a section class below: its type, its range (``Range``), its unit and its meaning
(``Doc``) and its default. From these declarations come the loader (msgspec checks types, ranges, unknown
keys; an error names the dotted key, e.g. ``control.kp``, the value found and what is allowed), the
configuration reference in docs/configuration.md, the commented defaults in ``config/tvc.toml`` and the
MAVLink tunables' ranges and defaults (``tvc.control.params``). Units are in the key names (``_mm``, ``_deg``,
``_n``, ``_hz``, ``_s``) and again in ``Doc``. Nothing deeper in the code sees a raw dict.

Adding a key is one line in its section; adding a section, e.g. ``[cia402]``, is a class and one field::

    class Cia402Config(Section, frozen=True):  # frozen=True again: mypy needs it on every section
        '''CiA 402 drives (this docstring heads the section in the docs and in config/tvc.toml).'''

        enabled: Annotated[bool, Doc("drive the actuators through CiA 402")] = False
        sync_period_ms: Annotated[int, Range(1, 100), Doc("the SYNC period", "ms")] = 5
        mode: Annotated[Literal["csp", "pp"], Doc('"csp": cyclic synchronous position; "pp": profile')] = "csp"
        node_ids: Annotated[Vec3[Annotated[int, Range(1, 127)]], Doc("legs 1, 2, 3")] = (1, 2, 3)

        def checked(self) -> Self:  # only for rules across keys: a range belongs in the declaration
            if self.mode == "pp" and self.sync_period_ms < 2:
                raise Invalid("sync_period_ms", f"{self.sync_period_ms} ms is too short for mode 'pp' (at least 2)")
            return self

    # in Config (for a table [parent.child]: in the parent section instead)
    cia402: Cia402Config = msgspec.field(default_factory=Cia402Config)

A key's type is one of float, int, bool, str, a ``Literal`` of strings, an enum, ``tuple[X, ...]``,
``Vec3[X]`` or ``Matrix[X]``; every key has a default and a ``Doc``, every number a ``Range`` (a test checks).
The errors are derived: nothing else to write. A MAVLink tunable is one ``ParamDef("TVC_X", "section.key")``
in ``tvc.control.params``. Then run ``python -m tvc.tools.config_doc``: it rewrites the reference, the TOML
file and the MAVLink table, which a test compares.
"""

import enum
import itertools
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Literal, Self, TypeVar, get_args, get_origin

import msgspec
from msgspec import Meta

from tvc.errors import ConfigError
from tvc.faults import FaultAction, FaultKind, SetpointTimeoutAction

_PACKAGE_DIR = Path(__file__).resolve().parent


def data_path(name: str) -> Path:
    """A file of the project's ``config/`` folder, from a checkout or from an installed wheel."""
    for candidate in (_PACKAGE_DIR.parents[1] / "config" / name, _PACKAGE_DIR / "_config" / name):
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"packaged configuration file {name!r} not found")


def default_config_path() -> Path:
    """``config/tvc.toml``: the declared defaults, written out with their comments (generated)."""
    return data_path("tvc.toml")


def Range(lo: float, hi: float) -> Meta:
    """The closed range a number (or each number of a list) must lie in."""
    return Meta(ge=lo, le=hi)


def Doc(text: str, unit: str = "") -> Meta:
    """A key's meaning and unit, for the errors, the docs and the TOML comments."""
    return Meta(description=text, extra={"unit": unit})


class Invalid(Exception):
    """Raised by a section's ``checked``: ``key`` (within the section) breaks a rule across keys."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(key, message)
        self.key, self.message = key, message


class Section(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A TOML table: frozen, typed, every key with a default."""

    def checked(self) -> Self:
        """Rules across keys that a per-key range cannot state; may return a normalised copy."""
        return self


T = TypeVar("T")
Vec3 = tuple[T, T, T]
Matrix = tuple[tuple[T, ...], ...]
_MOUNT_AFT_MAX_DEG = 45.0  # the thruster must push the vehicle roughly forward at neutral
# the faults of the actuators and sensors must act; only the load faults (LOAD_FAULTS) may be only reported
Acting = Annotated[FaultAction, Meta(extra={"choices": (FaultAction.HOLD.value, FaultAction.DISABLE.value)})]
# the load faults may also be only reported; a critical adapter's loss (its actuators are sound) may take the thruster to neutral
Reporting = Annotated[
    FaultAction, Meta(extra={"choices": (FaultAction.HOLD.value, FaultAction.DISABLE.value, FaultAction.REPORT.value)})
]
Neutralising = Annotated[
    FaultAction, Meta(extra={"choices": (FaultAction.HOLD.value, FaultAction.DISABLE.value, FaultAction.NEUTRAL.value)})
]


class GeometryConfig(Section, frozen=True):
    """Paper Table 1. The legs stand at azimuth -90°, 30°, 150° (mechanism.md)."""

    base_radius_mm: Annotated[float, Range(1.0, 2000.0), Doc("r1, base circle through A_i", "mm")] = 100.0
    platform_radius_mm: Annotated[float, Range(1.0, 2000.0), Doc("r2, platform circle through C_i", "mm")] = 60.0
    home_height_mm: Annotated[float, Range(1.0, 5000.0), Doc("h, Pz of the platform centre, held by the controller", "mm")] = (
        330.0
    )
    revolute_height_mm: Annotated[
        float, Range(0.0, 1000.0), Doc("h_r, revolute axes above the base plane; below home_height_mm", "mm")
    ] = 10.0

    def checked(self) -> Self:
        if self.revolute_height_mm >= self.home_height_mm:
            raise Invalid("revolute_height_mm", f"{self.revolute_height_mm} must be below home_height_mm {self.home_height_mm}")
        return self


class LimitsConfig(Section, frozen=True):
    """The stroke, the thrust-axis cone and the joints' ranges."""

    stroke_min_mm: Annotated[
        float, Range(1.0, 5000.0), Doc("actuator stroke; the paper gives none (its FK study spans 310-340 mm)", "mm")
    ] = 300.0
    stroke_max_mm: Annotated[float, Range(1.0, 5000.0), Doc("actuator stroke, the longest", "mm")] = 340.0
    tilt_max_deg: Annotated[
        float, Range(0.5, 45.0), Doc("thrust-axis cone; the paper's design limit is 15°, its trajectory 20°", "deg")
    ] = 20.0
    revolute_min_deg: Annotated[float, Range(1.0, 179.0), Doc("leg against the base plane (82.875° at home)", "deg")] = 60.0
    revolute_max_deg: Annotated[float, Range(1.0, 179.0), Doc("leg against the base plane, the largest", "deg")] = 100.0
    spherical_max_deg: Annotated[float, Range(1.0, 90.0), Doc("leg against the platform normal (7.125° at home)", "deg")] = 30.0

    def checked(self) -> Self:
        if self.stroke_min_mm >= self.stroke_max_mm:
            raise Invalid("stroke_min_mm", f"{self.stroke_min_mm} must be below stroke_max_mm {self.stroke_max_mm}")
        if self.revolute_min_deg >= self.revolute_max_deg:
            raise Invalid("revolute_min_deg", f"{self.revolute_min_deg} must be below revolute_max_deg {self.revolute_max_deg}")
        return self


def _unit(vec: tuple[float, float, float], key: str) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in vec))
    if norm < 1e-9:
        raise Invalid(key, f"{list(vec)} has zero length; give a direction")
    return (vec[0] / norm, vec[1] / norm, vec[2] / norm)


class EnvironmentConfig(Section, frozen=True):
    """Gravity, the water and its flow past the duct."""

    gravity_direction: Annotated[
        Vec3[Annotated[float, Range(-1e3, 1e3)]],
        Doc("base frame, scaled to unit length; the paper's figures and mechanism.md's table use -z"),
    ] = (0.0, 0.0, -1.0)
    gravity_ms2: Annotated[float, Range(0.0, 20.0), Doc("gravity", "m/s²")] = 9.81
    water_density_kg_m3: Annotated[float, Range(0.0, 2000.0), Doc("the water's density", "kg/m³")] = 1025.0
    flow_speed_ms: Annotated[
        float, Range(0.0, 10.0), Doc("water speed past the duct; 2.5 m/s is the paper's CFD case", "m/s")
    ] = 0.0
    flow_direction: Annotated[
        Vec3[Annotated[float, Range(-1e3, 1e3)]],
        Doc("base frame, scaled to unit length: the relative flow at the stern of a vehicle moving forward"),
    ] = (0.0, 0.0, 1.0)

    def checked(self) -> Self:
        return msgspec.structs.replace(
            self,
            gravity_direction=_unit(self.gravity_direction, "gravity_direction"),
            flow_direction=_unit(self.flow_direction, "flow_direction"),
        )


class PlatformConfig(Section, frozen=True):
    """Paper Table 2: the moving platform with the duct and the propeller."""

    weight_n: Annotated[float, Range(0.0, 1e4), Doc("F_g-p, at cg_mm along the normal from P", "N")] = 100.0
    cg_mm: Annotated[float, Range(-1000.0, 1000.0), Doc("centre of gravity along the normal from P", "mm")] = 35.0
    buoyancy_n: Annotated[float, Range(0.0, 1e4), Doc("F_b-p, at cb_mm along the normal", "N")] = 30.0
    cb_mm: Annotated[float, Range(-1000.0, 1000.0), Doc("centre of buoyancy along the normal from P", "mm")] = 70.0
    inertia_kgm2: Annotated[Vec3[Annotated[float, Range(1e-6, 1e3)]], Doc("principal inertias", "kg·m²")] = (3.2, 3.2, 1.54)
    thrust_n: Annotated[float, Range(0.0, 1e4), Doc("T_p, along the normal", "N")] = 200.0
    thrust_sign: Annotated[
        float, Range(-1.0, 1.0), Doc("-1: the propeller pushes the platform towards the base (vehicle forward); or 1")
    ] = -1.0

    def checked(self) -> Self:
        if self.thrust_sign not in (-1.0, 1.0):
            raise Invalid("thrust_sign", f"{self.thrust_sign} must be -1 (thrust pushes the platform towards the base) or 1")
        return self


class ActuatorConfig(Section, frozen=True):
    """Paper Table 2, per actuator."""

    weight_n: Annotated[float, Range(0.0, 1e4), Doc("each actuator's weight", "N")] = 20.0
    cg_fraction: Annotated[float, Range(0.0, 1.0), Doc("where along the leg its weight acts")] = 0.5
    buoyancy_mode: Annotated[
        Literal["fixed", "displacement"],
        Doc('"fixed": buoyancy_fixed_n at mid-leg (the paper\'s 4.7 N); "displacement": from the diameters below'),
    ] = "fixed"
    buoyancy_fixed_n: Annotated[float, Range(0.0, 1e4), Doc("buoyancy in the fixed mode", "N")] = 4.7
    cylinder_diameter_mm: Annotated[float, Range(0.0, 1000.0), Doc("d_r", "mm")] = 50.0
    rod_diameter_mm: Annotated[float, Range(0.0, 1000.0), Doc("d_t", "mm")] = 10.0
    cylinder_length_mm: Annotated[float, Range(0.0, 5000.0), Doc("l_r", "mm")] = 250.0
    inertia_kgm2: Annotated[Vec3[Annotated[float, Range(0.0, 1e3)]], Doc("I_i as printed (large)", "kg·m²")] = (24.5, 24.5, 0.1)
    moving_mass_kg: Annotated[float, Range(0.0, 100.0), Doc("m_t, the rod's translating mass", "kg")] = 0.1
    pid_p: Annotated[float, Range(0.0, 1e9), Doc("the paper's actuator loop: force per length error", "N/m")] = 60000.0
    pid_i: Annotated[float, Range(0.0, 1e9), Doc("the paper's actuator loop: integral", "N/(m·s)")] = 40000.0
    pid_d: Annotated[float, Range(0.0, 1e9), Doc("the paper's actuator loop: derivative", "N·s/m")] = 15000.0


Coefficients = Annotated[Matrix[Annotated[float, Range(-10.0, 10.0)]], Doc("one row per speed_ms, one column per aoa_deg")]


class DuctConfig(Section, frozen=True):
    """Lift, drag and pitch-moment coefficients over angle of attack (columns) and flow speed (rows).
    The paper shows its CFD curves (Fig. 19) without numbers; the defaults are ring-wing-like illustrative values."""

    reference_area_m2: Annotated[float, Range(0.0, 100.0), Doc("duct diameter x chord", "m²")] = 0.024
    reference_length_m: Annotated[float, Range(0.0, 100.0), Doc("chord, for the moment", "m")] = 0.12
    center_of_pressure_mm: Annotated[float, Range(-2000.0, 2000.0), Doc("along the normal from P", "mm")] = 120.0
    aoa_deg: Annotated[
        tuple[Annotated[float, Range(0.0, 90.0)], ...], Meta(min_length=2), Doc("the tables' columns, increasing", "deg")
    ] = (0.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0)
    speed_ms: Annotated[
        tuple[Annotated[float, Range(0.0, 20.0)], ...], Meta(min_length=1), Doc("the tables' rows, increasing", "m/s")
    ] = (0.5, 1.5, 2.5)
    lift_coefficient: Coefficients = (
        (0.0, 0.11, 0.22, 0.33, 0.43, 0.52, 0.60, 0.67, 0.72),
        (0.0, 0.12, 0.23, 0.35, 0.46, 0.56, 0.64, 0.72, 0.78),
        (0.0, 0.12, 0.24, 0.36, 0.47, 0.57, 0.66, 0.74, 0.80),
    )
    drag_coefficient: Coefficients = (
        (0.07, 0.075, 0.09, 0.11, 0.14, 0.18, 0.22, 0.27, 0.32),
        (0.065, 0.07, 0.085, 0.105, 0.135, 0.175, 0.215, 0.265, 0.315),
        (0.06, 0.065, 0.08, 0.10, 0.13, 0.17, 0.21, 0.26, 0.31),
    )
    moment_coefficient: Coefficients = (
        (0.0, -0.01, -0.02, -0.03, -0.04, -0.05, -0.06, -0.065, -0.07),
        (0.0, -0.01, -0.02, -0.03, -0.04, -0.05, -0.06, -0.065, -0.07),
        (0.0, -0.01, -0.02, -0.03, -0.04, -0.05, -0.06, -0.065, -0.07),
    )

    def checked(self) -> Self:
        for key, axis in (("aoa_deg", self.aoa_deg), ("speed_ms", self.speed_ms)):
            if any(b <= a for a, b in itertools.pairwise(axis)):
                raise Invalid(key, f"{list(axis)} must increase strictly")
        rows, cols = len(self.speed_ms), len(self.aoa_deg)
        for key in ("lift_coefficient", "drag_coefficient", "moment_coefficient"):
            table = getattr(self, key)
            if len(table) != rows or any(len(row) != cols for row in table):
                found = [list(row) for row in table]
                raise Invalid(key, f"must be a list of {rows} rows of {cols} numbers (speed_ms x aoa_deg), found {found}")
        return self


class CanConfig(Section, frozen=True):
    """The bus to the three actuators."""

    interface: Annotated[Literal["socketcan", "virtual"], Doc("python-can interface")] = "socketcan"
    channel: Annotated[str, Doc("the CAN channel (a vehicle's: can0)")] = "vcan0"
    bitrate: Annotated[int, Range(10_000, 1_000_000), Doc("the bus's bit rate", "bit/s")] = 1_000_000
    node_ids: Annotated[Vec3[Annotated[int, Range(1, 63)]], Doc("legs 1, 2, 3; three different ids")] = (1, 2, 3)

    def checked(self) -> Self:
        if len(set(self.node_ids)) != 3:
            raise Invalid("node_ids", f"{list(self.node_ids)} must be three different integers in [1, 63]")
        return self


class MismatchConfig(Section, frozen=True):
    """firmware_sim: the simulated plant against the driver's model (1 and 0: the same plant)."""

    mass_scale: Annotated[float, Range(0.1, 10.0), Doc("platform and actuator weights and masses")] = 1.0
    inertia_scale: Annotated[float, Range(0.1, 10.0), Doc("platform and actuator inertias")] = 1.0
    buoyancy_scale: Annotated[float, Range(0.0, 10.0), Doc("platform and actuator buoyancy")] = 1.0
    duct_lift_scale: Annotated[float, Range(0.0, 10.0), Doc("the duct's lift coefficients")] = 1.0
    duct_drag_scale: Annotated[float, Range(0.0, 10.0), Doc("the duct's drag coefficients")] = 1.0
    duct_moment_scale: Annotated[float, Range(0.0, 10.0), Doc("the duct's moment coefficients")] = 1.0
    force_bias_n: Annotated[
        Vec3[Annotated[float, Range(-1000.0, 1000.0)]], Doc("added to each actuator's reported force", "N")
    ] = (0.0, 0.0, 0.0)
    force_noise_n: Annotated[float, Range(0.0, 1000.0), Doc("RMS noise on the reported force", "N")] = 0.0


class SimConfig(Section, frozen=True):
    """firmware_sim: the simulated actuators (tvc sim, tvc run --with-sim), their sensors and the plant."""

    physics_rate_hz: Annotated[float, Range(1000.0, 20000.0), Doc("fixed integration step of the plant", "Hz")] = 1000.0
    model_refresh_hz: Annotated[
        float,
        Range(1.0, 20000.0),
        Doc("mass matrix, loads and Jacobian recomputed at this rate, held in between; at most physics_rate_hz", "Hz"),
    ] = 50.0
    force_limit_n: Annotated[float, Range(1.0, 1e5), Doc("actuator force limit", "N")] = 1500.0
    max_velocity_mm_s: Annotated[float, Range(1.0, 10000.0), Doc("actuator speed limit", "mm/s")] = 100.0
    watchdog_timeout_ms: Annotated[
        int, Range(10, 60000), Doc("no target for this long: the firmware stops following (HOLDING)", "ms")
    ] = 200
    watchdog_action: Annotated[
        Literal["hold", "brake"], Doc('"hold": servo on the length at the trip; "brake": motor off, brake on')
    ] = "hold"
    feedback_rate_hz: Annotated[float, Range(1.0, 2000.0), Doc("feedback after every target, and at least this often", "Hz")] = (
        100.0
    )
    heartbeat_rate_hz: Annotated[float, Range(0.5, 100.0), Doc("the actuators' heartbeat", "Hz")] = 10.0
    sensor_resolution_mm: Annotated[float, Range(0.0, 1.0), Doc("length sensor: quantization", "mm")] = 0.001
    sensor_noise_mm: Annotated[float, Range(0.0, 10.0), Doc("length sensor: noise (1 sigma)", "mm")] = 0.002
    sensor_bias_mm: Annotated[Vec3[Annotated[float, Range(-10.0, 10.0)]], Doc("length sensor: bias per leg", "mm")] = (
        0.0,
        0.0,
        0.0,
    )
    sensor_rate_hz: Annotated[float, Range(1.0, 20000.0), Doc("length sensor: sampling", "Hz")] = 1000.0
    sensor_latency_ms: Annotated[float, Range(0.0, 100.0), Doc("length sensor: latency", "ms")] = 1.0
    boot_time_s: Annotated[float, Range(0.0, 60.0), Doc("BOOT state after power-up or reboot", "s")] = 0.2
    end_stop_margin_mm: Annotated[
        float, Range(0.0, 100.0), Doc("the mechanical end stops lie this far beyond the stroke limits", "mm")
    ] = 2.0
    seed: Annotated[int, Range(0, 2**31 - 1), Doc("the sensors' and forces' noise")] = 1
    mismatch: MismatchConfig = msgspec.field(default_factory=MismatchConfig)

    def checked(self) -> Self:
        if self.model_refresh_hz > self.physics_rate_hz:
            raise Invalid("model_refresh_hz", f"{self.model_refresh_hz} must not exceed physics_rate_hz {self.physics_rate_hz}")
        return self


class FaultActions(Section, frozen=True):
    """Per fault (docs/faults.md): "hold" the last targets, or "disable" (brakes on); the load faults may also
    "report" (events, log, MAVLink; the thruster goes on). One key per fault kind (tvc.faults.FaultKind), named as its value."""

    silent: Annotated[Acting, Doc("an actuator unheard")] = FaultAction.HOLD
    actuator_fault: Annotated[Acting, Doc("an actuator reports FAULT")] = FaultAction.DISABLE
    out_of_stroke: Annotated[Acting, Doc("a measured length outside the stroke")] = FaultAction.DISABLE
    sensor_jump: Annotated[Acting, Doc("a length changing by more than max_leg_jump_mm between frames")] = FaultAction.HOLD
    sensor_stuck: Annotated[Acting, Doc("a reading frozen while its leg should move")] = FaultAction.DISABLE
    leg_tracking: Annotated[Acting, Doc("a leg that does not follow its target")] = FaultAction.HOLD
    fk_failure: Annotated[Acting, Doc("no forward-kinematics solution for the lengths")] = FaultAction.HOLD
    bus_error: Annotated[Acting, Doc("the CAN bus in error")] = FaultAction.HOLD
    duct_fouling: Annotated[Reporting, Doc("a lateral load at the duct the model does not explain")] = FaultAction.REPORT
    leg_friction: Annotated[Reporting, Doc("a leg's force follows its speed beyond the model")] = FaultAction.REPORT
    adapter_dead: Annotated[
        Neutralising, Doc("a critical adapter (mavlink, can) lost; the others are reported and restarted ([adapters])")
    ] = FaultAction.NEUTRAL
    adapter_wedged: Annotated[Neutralising, Doc("a critical adapter without progress for adapters.wedge_timeout_s")] = (
        FaultAction.NEUTRAL
    )
    setpoint_timeout: Annotated[
        SetpointTimeoutAction, Doc('no setpoint for setpoint_timeout_s: "neutral" (α = β = 0, smoothly) or "hold"')
    ] = SetpointTimeoutAction.NEUTRAL

    def for_kind(self, kind: FaultKind) -> FaultAction:
        action: FaultAction = getattr(self, kind.value)
        return action


class ControlConfig(Section, frozen=True):
    """The driver's loop ([driver.md](driver.md)), its limiter, the tilt PID, the fault checks
    ([faults.md](faults.md)) and the load feedforward ([model-in-the-loop.md](model-in-the-loop.md))."""

    rate_hz: Annotated[
        float,
        Range(10.0, 2000.0),
        Doc("the control loop; 500 Hz and 1 kHz are tested in virtual time (over vcan: the benchmarks)", "Hz"),
    ] = 200.0
    setpoint_timeout_s: Annotated[
        float,
        Range(0.1, 10.0),
        Doc("a setpoint older than this is dropped: the thruster goes to neutral (fault_actions.setpoint_timeout)", "s"),
    ] = 1.0
    tilt_rate_max_deg_s: Annotated[float, Range(1.0, 1000.0), Doc("limiter: tilt rate per axis", "deg/s")] = 60.0
    tilt_accel_max_deg_s2: Annotated[float, Range(1.0, 100000.0), Doc("limiter: tilt acceleration per axis", "deg/s²")] = 300.0
    leg_speed_max_mm_s: Annotated[float, Range(1.0, 200.0), Doc("no leg target moves faster than this (no steps)", "mm/s")] = 80.0
    stroke_margin_mm: Annotated[
        float,
        Range(0.0, 50.0),
        Doc(
            "targets stay this far inside the stroke: room for the legs' dynamic overshoot and for the load feedforward's "
            'offsets (model-in-the-loop.md, "The stroke margin")',
            "mm",
        ),
    ] = 2.0
    kp: Annotated[
        float, Range(0.0, 20.0), Doc("tilt PID on the FK estimate, on top of the IK feedforward: proportional", "rad/rad")
    ] = 3.0
    ki: Annotated[float, Range(0.0, 200.0), Doc("tilt PID: integral", "1/s")] = 20.0
    kd: Annotated[float, Range(0.0, 2.0), Doc("tilt PID: derivative, on the measurement", "s")] = 0.0
    derivative_filter_hz: Annotated[float, Range(0.1, 1000.0), Doc("low-pass of the PID's derivative", "Hz")] = 20.0
    correction_max_deg: Annotated[
        float, Range(0.0, 10.0), Doc("output limit of the PID correction (anti-windup clamps the integral here)", "deg")
    ] = 5.0
    feedback_timeout_s: Annotated[float, Range(0.01, 1.0), Doc("an actuator unheard for longer is silent", "s")] = 0.1
    heartbeat_timeout_s: Annotated[float, Range(0.01, 60.0), Doc("an actuator without a heartbeat for longer is silent", "s")] = (
        0.35
    )
    enable_timeout_s: Annotated[float, Range(0.01, 60.0), Doc("ENABLE sent, ENABLED not reported within this: retried", "s")] = (
        1.0
    )
    startup_timeout_s: Annotated[
        float,
        Range(0.1, 600.0),
        Doc("an actuator not heard this long after start is reported silent (until then: booting)", "s"),
    ] = 2.0
    max_leg_jump_mm: Annotated[
        float, Range(0.01, 100.0), Doc("a measured length changing more than this between two frames is implausible", "mm")
    ] = 3.0
    stuck_time_s: Annotated[
        float, Range(0.01, 60.0), Doc("a reading frozen this long while its leg should move by stuck_error_mm: stuck", "s")
    ] = 0.3
    stuck_error_mm: Annotated[float, Range(0.01, 100.0), Doc("the motion a frozen reading misses (stuck_time_s)", "mm")] = 0.5
    tracking_error_mm: Annotated[
        float,
        Range(0.5, 100.0),
        Doc("an enabled leg this far from its target for tracking_time_s, moving less than 1 mm: leg_tracking", "mm"),
    ] = 8.0
    tracking_time_s: Annotated[float, Range(0.05, 60.0), Doc("how long a leg may miss its target (tracking_error_mm)", "s")] = 0.5
    fault_retry_s: Annotated[float, Range(0.1, 600.0), Doc("firmware faults: CLEAR_FAULT this often", "s")] = 2.0
    fault_retries: Annotated[int, Range(0, 1000), Doc("firmware faults: CLEAR_FAULT this many times, then stay in FAULT")] = 3
    stop_timeout_s: Annotated[float, Range(0.1, 60.0), Doc("SIGTERM: neutral, disable, exit within this", "s")] = 3.0
    load_feedforward: Annotated[bool, Doc("the model's leg forces as target offsets (model-in-the-loop.md)")] = True
    feedforward_lead_s: Annotated[
        float, Range(0.0, 0.1), Doc("the targets lead the trajectory by half a period plus this", "s")
    ] = 0.0
    feedforward_offset_max_mm: Annotated[
        float,
        Range(0.0, 100.0),
        Doc("bound of each offset (25 mm x the paper's P 60000 N/m = 1500 N, the force limit)", "mm"),
    ] = 25.0
    feedforward_step_max_mm: Annotated[
        float, Range(0.0, 100.0), Doc("an offset changes by at most this a tick (x P 60000 N/m: a 480 N force step)", "mm")
    ] = 8.0
    fault_actions: FaultActions = msgspec.field(default_factory=FaultActions)
    load_monitor: Annotated[
        bool,
        Doc(
            "thrust and lateral-load estimation, fouling and friction detection (50 Hz); a finding is reported "
            "(event, log, STATUSTEXT, loads records) and blocks arming only with mavlink.load_findings_block_arming"
        ),
    ] = True
    load_monitor_process: Annotated[
        bool,
        Doc("the service runs the load monitor in a process of its own, fed the loop's samples (false: in the loop's slack)"),
    ] = True
    fouling_tolerance_n: Annotated[
        float,
        Range(1.0, 500.0),
        Doc("what the model may get wrong before a lateral load or a leg's friction is a finding", "N"),
    ] = 10.0
    actuator_watchdog_ms: Annotated[
        int,
        Range(0, 60000),
        Doc(
            ">0: set in each actuator before ENABLE (0: its own, 200 ms): missing targets this long, it holds its length "
            "instead of running on to the last, which leads by the feedforward's offsets; at least three periods and "
            "10 ms; off by default: on a starved host its trips reset fault checks (model-in-the-loop.md)",
            "ms",
        ),
    ] = 0

    def checked(self) -> Self:
        least_ms = max(10.0, 3 * 1000.0 / self.rate_hz)
        if 0 < self.actuator_watchdog_ms < least_ms:
            raise Invalid(
                "actuator_watchdog_ms",
                f"{self.actuator_watchdog_ms} ms trips on late ticks: 0 (the firmware's own) or at least "
                f"{least_ms:g} ms (three periods at rate_hz {self.rate_hz:g}, the firmware's 10 ms at least)",
            )
        return self


class MavlinkConfig(Section, frozen=True):
    """The thruster as a Gimbal Protocol v2 gimbal device ([mavlink.md](mavlink.md#reference))."""

    enabled: Annotated[bool, Doc("serve the gimbal device")] = True
    connection: Annotated[str, Doc("udpin/udpout:HOST:PORT, tcp:HOST:PORT, or /dev/ttyX,BAUD")] = "udpin:127.0.0.1:14600"
    system_id: Annotated[int, Range(1, 255), Doc("the vehicle's")] = 1
    component_id: Annotated[int, Range(1, 255), Doc("MAV_COMP_ID_GIMBAL (a second thruster: 171, GIMBAL2)")] = 154
    status_rate_hz: Annotated[float, Range(1.0, 50.0), Doc("GIMBAL_DEVICE_ATTITUDE_STATUS", "Hz")] = 10.0
    heartbeat_rate_hz: Annotated[float, Range(0.2, 10.0), Doc("HEARTBEAT", "Hz")] = 1.0
    mount_rpy_deg: Annotated[
        Vec3[Annotated[float, Range(-180.0, 180.0)]],
        Doc("the base frame in the vehicle body frame (FRD), Z-Y-X; the default puts base z aft", "deg"),
    ] = (0.0, -90.0, 0.0)
    signing_key_file: Annotated[str, Doc('32-byte key as 64 hex digits; "" = no signing')] = ""
    signing_required: Annotated[bool, Doc("true: unsigned setpoints and parameter sets are rejected")] = False
    state_dir: Annotated[str, Doc("tuned parameters and the signing timestamp persist here")] = "state"
    load_findings_block_arming: Annotated[
        bool, Doc("a reported load finding sets MOTOR_ERROR: ArduPilot's mount is not healthy and refuses arming")
    ] = False

    def checked(self) -> Self:
        if self.signing_required and not self.signing_key_file:
            raise Invalid("signing_required", "true needs signing_key_file (a file with the 32-byte key in hex)")
        r, p, y = (math.radians(a) for a in self.mount_rpy_deg)
        aft = -(math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r))  # base z · body −x
        if aft < math.cos(math.radians(_MOUNT_AFT_MAX_DEG)):
            raise Invalid(
                "mount_rpy_deg",
                f"{list(self.mount_rpy_deg)} points the propeller axis (base z) "
                f"{math.degrees(math.acos(max(-1.0, min(1.0, aft)))):.0f}° from aft; "
                f"it must be within {_MOUNT_AFT_MAX_DEG:g}° (e.g. [0, -90, 0])",
            )
        scheme = self.connection.split(":", 1)[0]
        if scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin") and not self.connection.startswith("/dev/"):
            raise Invalid(
                "connection",
                f"{self.connection!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial device "
                "/dev/...[,BAUD]",
            )
        return self


def host_port(text: str, key: str) -> tuple[str, int]:
    """``HOST:PORT`` (an IPv6 host in brackets) → (host, port); port 0 lets the system choose one."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not (port.isascii() and port.isdigit()) or int(port) > 65535:
        raise ConfigError(key, f"{text!r} is not HOST:PORT, e.g. 127.0.0.1:8765")
    return host, int(port)


class TelemetryConfig(Section, frozen=True):
    """Zenoh, the MCAP recording and the live view ([telemetry.md](telemetry.md#reference))."""

    key_prefix: Annotated[str, Doc("Zenoh keys below it, no wildcards (README: keys and schemas)")] = "auv/tvc"
    state_rate_hz: Annotated[float, Range(0.5, 1000.0), Doc("the state sample published and recorded", "Hz")] = 20.0
    zenoh_enabled: Annotated[bool, Doc("publish over Zenoh")] = True
    zenoh_mode: Annotated[Literal["peer", "client"], Doc('"client" needs zenoh_connect: a router')] = "peer"
    zenoh_connect: Annotated[tuple[str, ...], Doc('endpoints, e.g. ["tcp/127.0.0.1:7447"]')] = ()
    zenoh_listen: Annotated[tuple[str, ...], Doc("loopback only; multicast scouting is always off")] = ("tcp/127.0.0.1:0",)
    zenoh_config_file: Annotated[
        str, Doc("a Zenoh JSON5 file laid over this (TLS): config/zenoh-tls-example.json5 (docs/security.md)")
    ] = ""
    zenoh_commands: Annotated[
        bool, Doc("queryables cmd/estop and cmd/clear (`tvc estop`); who may: config/zenoh-router-roles.json5")
    ] = True
    record: Annotated[bool, Doc("MCAP recording")] = True
    record_dir: Annotated[str, Doc("where the recordings go")] = "recordings"
    record_can: Annotated[bool, Doc("also the raw CAN frames")] = False
    rotate_size_mb: Annotated[float, Range(0.01, 100000.0), Doc("a new recording file after this size", "MB")] = 64.0
    rotate_duration_s: Annotated[float, Range(1.0, 86400.0), Doc("a new recording file after this time", "s")] = 600.0
    queue_size: Annotated[int, Range(10, 1_000_000), Doc("per consumer; a full queue drops its oldest item (counted)")] = 2000
    foxglove: Annotated[
        str, Doc('live view over the Foxglove WebSocket protocol, HOST:PORT e.g. "127.0.0.1:8765"; "" = off (tvc run --foxglove)')
    ] = ""
    foxglove_backlog: Annotated[
        int, Range(16, 100_000), Doc("messages kept per live-view client; a slow client loses its oldest (counted)")
    ] = 256

    def checked(self) -> Self:
        if self.foxglove:
            try:
                host_port(self.foxglove, "foxglove")
            except ConfigError as exc:
                raise Invalid("foxglove", str(exc).removeprefix("foxglove: ")) from None
        prefix = self.key_prefix
        if not prefix or prefix.startswith("/") or prefix.endswith("/") or any(c in prefix for c in "*$?#"):
            raise Invalid("key_prefix", f"{prefix!r} is not a Zenoh key expression without wildcards")
        return self


class AdaptersConfig(Section, frozen=True):
    """The service's supervisor of its adapters (tvc.service.supervise; [faults.md](faults.md), "When an adapter fails")."""

    wedge_timeout_s: Annotated[float, Range(0.5, 600.0), Doc("no progress (a cycle of its loop) this long: wedged", "s")] = 3.0
    restart: Annotated[bool, Doc("restart a failed adapter that is not critical (Zenoh, recorder, Foxglove, script)")] = True
    restart_backoff_s: Annotated[
        float, Range(0.05, 600.0), Doc("the first restart's delay after the fault; doubled for each further failure", "s")
    ] = 1.0
    restart_backoff_max_s: Annotated[
        float, Range(0.05, 3600.0), Doc("the delay's cap; a restarted adapter sound this long is forgiven", "s")
    ] = 30.0

    def checked(self) -> Self:
        if self.restart_backoff_max_s < self.restart_backoff_s:
            raise Invalid(
                "restart_backoff_max_s",
                f"{self.restart_backoff_max_s} must not be below restart_backoff_s {self.restart_backoff_s}",
            )
        return self


class Cia402Config(Section, frozen=True):
    """``[actuators.cia402]``: CANopen drives with the CiA 402 profile ([cia402.md](cia402.md)). Per leg (the node ids
    are ``can.node_ids``): the EDS/DCF, the position scale and sense; then the identity to check and the boot's
    parameters. ``length_mm = offset_mm + direction * position / increments_per_mm``."""

    eds: Annotated[Vec3[str], Doc("EDS or DCF per leg, relative to config/ unless absolute")] = (
        "tvc_drive.eds",
        "tvc_drive.eds",
        "tvc_drive.eds",
    )
    increments_per_mm: Annotated[Vec3[Annotated[float, Range(1e-3, 1e7)]], Doc("position factor per leg", "increments/mm")] = (
        1000.0,
        1000.0,
        1000.0,
    )
    offset_mm: Annotated[Vec3[Annotated[float, Range(-10000.0, 10000.0)]], Doc("the leg length at position 0", "mm")] = (
        0.0,
        0.0,
        0.0,
    )
    direction: Annotated[
        Vec3[Annotated[int, Range(-1, 1)]], Doc("1: position grows with the leg length; -1: it shrinks (0 is refused)")
    ] = (1, 1, 1)
    rated_force_n: Annotated[
        Vec3[Annotated[float, Range(0.0, 1e6)]], Doc("force at 1000 per mille of 0x6077; 0: not mapped (no force)", "N")
    ] = (1500.0, 1500.0, 1500.0)
    vendor_id: Annotated[int, Range(0, 0xFFFFFFFF), Doc("0x1018 sub 1, checked at boot")] = 0x00000C1A
    product_code: Annotated[int, Range(0, 0xFFFFFFFF), Doc("0x1018 sub 2, checked at boot")] = 0x00007C01
    mode: Annotated[Literal["csp", "pp"], Doc('"csp": cyclic synchronous position (mode 8); "pp": profile position (mode 1)')] = (
        "csp"
    )
    boot_timeout_s: Annotated[
        float, Range(0.01, 60.0), Doc("per attempt: NMT reset communication to each node's boot-up", "s")
    ] = 1.0
    boot_retries: Annotated[int, Range(0, 10), Doc("boot attempts after the first")] = 3
    sdo_timeout_s: Annotated[float, Range(0.01, 10.0), Doc("an SDO answer's timeout", "s")] = 0.3
    heartbeat_producer_ms: Annotated[
        int, Range(1, 10000), Doc("0x1017 written to each drive; at most half of control.heartbeat_timeout_s", "ms")
    ] = 100
    limit_margin_mm: Annotated[float, Range(0.0, 100.0), Doc("0x607D: the stroke widened by this on each side", "mm")] = 1.0
    following_error_window_mm: Annotated[float, Range(0.01, 1000.0), Doc("0x6065", "mm")] = 20.0
    following_error_timeout_ms: Annotated[int, Range(0, 65535), Doc("0x6066", "ms")] = 200
    quick_stop_option_code: Annotated[int, Range(0, 8), Doc("0x605A; 5-8 stay in quick stop active (the e-stop latch)")] = 6
    tpdo_missing_syncs: Annotated[
        int, Range(1, 1000), Doc("a drive whose TPDO is missing this many SYNCs in a row is silent")
    ] = 20
    pp_velocity_mm_s: Annotated[float, Range(1.0, 10000.0), Doc("0x6081 in profile position mode", "mm/s")] = 200.0

    def checked(self) -> Self:
        if not all(self.eds):
            raise Invalid("eds", f"{list(self.eds)} must be three file names (EDS or DCF)")
        if any(d not in (-1, 1) for d in self.direction):
            raise Invalid("direction", f"{list(self.direction)} must be three of 1 or -1")
        return self


class ActuatorsConfig(Section, frozen=True):
    """Which protocol the actuators speak."""

    protocol: Annotated[
        Literal["dbc", "cia402"], Doc('"dbc": the project\'s protocol (config/actuators.dbc); "cia402": CANopen drives')
    ] = "dbc"
    cia402: Cia402Config = msgspec.field(default_factory=Cia402Config)


class Config(Section, frozen=True):
    """The whole configuration: one field per TOML table."""

    geometry: GeometryConfig = msgspec.field(default_factory=GeometryConfig)
    limits: LimitsConfig = msgspec.field(default_factory=LimitsConfig)
    environment: EnvironmentConfig = msgspec.field(default_factory=EnvironmentConfig)
    platform: PlatformConfig = msgspec.field(default_factory=PlatformConfig)
    actuator: ActuatorConfig = msgspec.field(default_factory=ActuatorConfig)
    duct: DuctConfig = msgspec.field(default_factory=DuctConfig)
    can: CanConfig = msgspec.field(default_factory=CanConfig)
    sim: SimConfig = msgspec.field(default_factory=SimConfig)
    control: ControlConfig = msgspec.field(default_factory=ControlConfig)
    mavlink: MavlinkConfig = msgspec.field(default_factory=MavlinkConfig)
    telemetry: TelemetryConfig = msgspec.field(default_factory=TelemetryConfig)
    adapters: AdaptersConfig = msgspec.field(default_factory=AdaptersConfig)
    actuators: ActuatorsConfig = msgspec.field(default_factory=ActuatorsConfig)
    source: str = "<defaults>"  # where the values came from; not a key

    def to_dict(self) -> dict[str, Any]:
        """The effective configuration as plain data (what ``tvc check-config`` prints)."""
        data: dict[str, Any] = msgspec.to_builtins(self)
        return data

    def checked(self) -> Self:
        g, lim = self.geometry, self.limits
        home_mm = math.hypot(g.base_radius_mm - g.platform_radius_mm, g.home_height_mm - g.revolute_height_mm)
        if not lim.stroke_min_mm <= home_mm <= lim.stroke_max_mm:
            raise Invalid(
                "limits.stroke_min_mm",
                f"the home leg length {home_mm:.3f} mm must lie inside the stroke [{lim.stroke_min_mm}, {lim.stroke_max_mm}] mm",
            )
        c, hb_ms = self.actuators.cia402, self.control.heartbeat_timeout_s * 1000
        if self.actuators.protocol == "cia402" and c.heartbeat_producer_ms * 2 > hb_ms:
            raise Invalid(
                "actuators.cia402.heartbeat_producer_ms",
                f"{c.heartbeat_producer_ms} ms must be at most half of control.heartbeat_timeout_s ({hb_ms:g} ms)",
            )
        return self


# -- what the declarations say, for the loader's messages, the docs and the MAVLink parameters ----------------


@dataclass(frozen=True)
class Setting:
    """One key as declared: ``key`` is its dotted path (``control.kp``)."""

    key: str
    type: str  # in words: "number", "integer", "true or false", "string", "list of 3 numbers", ...
    default: object  # as TOML writes it: lists for tuples, an enum's value
    lo: float | None  # the range of the number, or of each number of the list
    hi: float | None
    unit: str
    description: str
    choices: tuple[str, ...]  # the allowed values of a choice, else ()
    allowed: str  # what the errors say is allowed: "a number in [1.0, 2000.0] mm"
    item: str  # the same for one element of a list: "a number in [-1000.0, 1000.0]"


@dataclass(frozen=True)
class SectionInfo:
    """One table: ``key`` is its dotted path (``control.fault_actions``); ``doc`` its class's docstring."""

    key: str
    cls: type[Section]
    doc: str


def _metas(tp: Any) -> tuple[Any, list[Meta]]:
    metas: list[Meta] = []
    while get_origin(tp) is Annotated:
        metas += [m for m in tp.__metadata__ if isinstance(m, Meta)]
        tp = tp.__origin__
    return tp, metas


def _words(tp: Any, unit: str) -> tuple[str, str, str, float | None, float | None, tuple[str, ...]]:
    """(type in words, allowed, allowed in the plural, lo, hi, choices) of a declared type."""
    tp, metas = _metas(tp)
    lo = next((m.ge for m in metas if m.ge is not None), None)
    hi = next((m.le for m in metas if m.le is not None), None)
    extra: dict[str, Any] = {k: v for m in metas for k, v in (m.extra or {}).items()}
    choices: tuple[str, ...] = tuple(extra.get("choices", ()))
    if tp is float or tp is int:
        fmt = float if tp is float else int
        rng = f" in [{fmt(lo)}, {fmt(hi)}]" if lo is not None and hi is not None else ""
        rng += f" {unit}" if unit and rng else ""
        word = "number" if tp is float else "integer"
        return word, f"a{'n' if tp is int else ''} {word}{rng}", f"{word}s{rng}", lo, hi, ()
    if tp is bool:
        return "true or false", "true or false", "booleans", None, None, ()
    if tp is str:
        return "string", "a string", "strings", None, None, ()
    if get_origin(tp) is Literal or (isinstance(tp, type) and issubclass(tp, enum.Enum)):
        choices = choices or tuple(get_args(tp) if get_origin(tp) is Literal else (e.value for e in tp))
        listed = ", ".join(map(repr, choices))
        return "choice", f"one of {listed}", f"values of {listed}", None, None, choices
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            _, _, plural, lo, hi, _ = _words(args[0], unit)
            least = next((m.min_length for m in metas if m.min_length is not None), 0)
            what = f"list of {f'at least {least} ' if least > 1 else ''}{plural}"
            article = "a non-empty" if least == 1 else "a"
            return what, f"{article} {what}", what.replace("list of", "lists of", 1), lo, hi, ()
        _, _, plural, lo, hi, _ = _words(args[0], unit)
        return f"list of {len(args)} {plural}", f"a list of {len(args)} {plural}", f"lists of {len(args)} {plural}", lo, hi, ()
    raise TypeError(f"tvc.config cannot describe the type {tp!r}")


def _item(tp: Any, unit: str) -> str:
    inner, _ = _metas(tp)
    while get_origin(inner) is tuple:
        tp = get_args(inner)[0]
        inner, _ = _metas(tp)
    return _words(tp, unit)[1]


def _plain(value: Any) -> object:
    plain: object = msgspec.to_builtins(value)
    return [_plain(v) for v in plain] if isinstance(plain, (list, tuple)) else plain


@cache
def _catalogue() -> tuple[tuple[SectionInfo, ...], tuple[Setting, ...]]:
    sections: list[SectionInfo] = []
    settings: list[Setting] = []

    def walk(cls: type[Section], at: str) -> None:
        sections.append(SectionInfo(at, cls, " ".join((cls.__doc__ or "").split())))
        nested = []
        for f in msgspec.structs.fields(cls):
            key = f"{at}.{f.name}" if at else f.name
            inner, metas = _metas(f.type)
            if isinstance(inner, type) and issubclass(inner, Section):
                nested.append((inner, key))
                continue
            if cls is Config:
                continue  # source
            unit = next((m.extra["unit"] for m in metas if m.extra and "unit" in m.extra), "")
            text = next((m.description for m in metas if m.description), "")
            kind, allowed, _, lo, hi, choices = _words(f.type, unit)
            settings.append(Setting(key, kind, _plain(f.default), lo, hi, unit, text, choices, allowed, _item(f.type, unit)))
        for inner, key in nested:
            walk(inner, key)

    walk(Config, "")
    return tuple(sections[1:]), tuple(settings)


def sections() -> tuple[SectionInfo, ...]:
    """Every table, in the order the TOML file and the docs list them."""
    return _catalogue()[0]


def settings() -> tuple[Setting, ...]:
    """Every key, in the order the TOML file and the docs list them."""
    return _catalogue()[1]


@cache
def setting(key: str) -> Setting:
    """The declaration of one dotted key (``control.kp``)."""
    for s in settings():
        if s.key == key:
            return s
    raise KeyError(key)


# -- the loader -------------------------------------------------------------------------------------------


def _checked(obj: Section, at: str) -> Section:
    """``obj`` with the declared choices and each section's ``checked`` applied, the innermost first."""
    changes = {}
    for name in obj.__struct_fields__:
        value = getattr(obj, name)
        key = f"{at}.{name}" if at else name
        if isinstance(value, Section):
            new = _checked(value, key)
            if new is not value:
                changes[name] = new
        elif isinstance(value, enum.Enum) and (s := setting(key)).choices and value.value not in s.choices:
            raise ConfigError(key, f"{value.value!r} is not one of {', '.join(map(repr, s.choices))}")
    if changes:
        obj = msgspec.structs.replace(obj, **changes)
    try:
        return obj.checked()
    except Invalid as exc:
        raise ConfigError(f"{at}.{exc.key}" if at else exc.key, exc.message) from None


_AT = re.compile(r"(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?", re.S)
_STEP = re.compile(r"\.(\w+)|\[(\d+)\]")


def _found(raw: Any, path: str) -> Any:
    try:
        for name, index in _STEP.findall(path):
            raw = raw[name] if name else raw[int(index)]
    except (KeyError, IndexError, TypeError):
        return None
    return raw


def _section_at(key: str) -> type[Section]:
    return next(s.cls for s in (SectionInfo("", Config, ""), *sections()) if s.key == key)


def _config_error(exc: msgspec.ValidationError, raw: Mapping[str, Any]) -> ConfigError:
    """msgspec's message in the project's words: the dotted key, the value found and what is allowed."""
    m = _AT.fullmatch(str(exc))
    assert m is not None
    msg, path = m["msg"], m["path"] or ""
    key = path.removeprefix(".")
    unknown = re.fullmatch(r"Object contains unknown field `(.*)`", msg)
    if unknown:
        known = ", ".join(name for name in _section_at(key).__struct_fields__ if name != "source")
        return ConfigError(f"{key}.{unknown[1]}" if key else unknown[1], f"unknown key (known keys here: {known})")
    value = _found(raw, path)
    try:
        s = setting(re.sub(r"\[\d+\]", "", key))
    except KeyError:  # a table
        return ConfigError(key, f"must be a table, found {type(value).__name__} {value!r}")
    if msg.startswith("Invalid enum value"):
        return ConfigError(key, f"{value!r} is not one of {', '.join(map(repr, s.choices))}")
    if re.match(r"Expected `(float|int)` [<>]=", msg):
        unit = f" {s.unit}" if s.unit else ""
        fmt = float if "`float`" in msg else int
        return ConfigError(key, f"{value!r} is outside the allowed range [{fmt(s.lo or 0)}, {fmt(s.hi or 0)}]{unit}")
    allowed = s.item if key != s.key and not isinstance(value, list) else s.allowed
    return ConfigError(key, f"must be {allowed}, found {value!r}")


def config_from_dict(raw: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Validate a parsed document; a key it does not state takes its declared default."""
    if isinstance(raw, Mapping) and "source" in raw:
        raise ConfigError("source", "unknown key (it is not a section)")
    try:
        cfg = msgspec.convert(raw, Config)
    except msgspec.ValidationError as exc:
        raise _config_error(exc, raw) from None
    checked = _checked(cfg, "")
    assert isinstance(checked, Config)
    return msgspec.structs.replace(checked, source=source)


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
    """The declared defaults, with the file at ``path`` and then ``overrides`` laid over them.

    A vehicle's file states only what differs from the defaults; a key they do not know is an error, so a
    typo never passes silently.
    """
    raw: dict[str, Any] = {}
    sources = ["<defaults>"]
    if path is not None:
        raw = _read_toml(Path(path))
        sources.append(str(path))
    if overrides:
        raw = merge(raw, overrides)
        sources.append("<overrides>")
    return config_from_dict(raw, source=" + ".join(sources))
