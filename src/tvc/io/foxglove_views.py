"""Foxglove's own message types, built from the tick's records: ``/tf``, ``/tvc/log`` and ``/tvc/scene``.

- ``foxglove.FrameTransform``: ``tvc_base`` → ``tvc_platform`` from the FK estimate (metres).
- ``foxglove.Log``: every event, its level from ``tvc.control.status.severity`` (state changes and faults
  cleared INFO, a lost setpoint stream and a fault that holds WARNING, a fault that disables ERROR).
- ``foxglove.SceneUpdate``: the mechanism in the ``/tf`` frames: the base plate and the three legs between
  their joints in ``tvc_base`` (each leg coloured by its actuator: grey idle, green to red with the load while
  enabled, amber holding, red fault or e-stop, dark and faint when unheard), the platform, the duct and the
  thrust direction (an arrow along the platform normal) in ``tvc_platform``.

The schemas are the official ones, copied unchanged from the npm package ``@foxglove/schemas`` 2.1.0
(``dist/jsonschema``) into ``foxglove_schemas/``; the messages are plain JSON data in those shapes (tested
against them), not records of our own.
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import Any

from tvc.config import Config
from tvc.control.status import (
    ActuatorView,
    EstimateView,
    Event,
    FaultCleared,
    FaultRaised,
    GainsEvent,
    GainsSource,
    SetpointEvent,
    Severity,
    StateChanged,
    TickStatus,
    severity,
)
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.spatial import Mat3, quaternion_from_matrix, rotation_zyx
from tvc.protocol.codec import FirmwareState
from tvc.units import NS_PER_S

BASE_FRAME, PLATFORM_FRAME = "tvc_base", "tvc_platform"
_SCHEMA_DIR = Path(__file__).with_name("foxglove_schemas")
_LOG_LEVEL = {Severity.INFO: 2, Severity.WARNING: 3, Severity.ERROR: 4}  # foxglove.LogLevel
_LINE_STRIP = 0  # foxglove.LineType
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_X_TO_Z = {"x": 0.0, "y": -math.sqrt(0.5), "z": 0.0, "w": math.sqrt(0.5)}  # an arrow points along +x; turn it to +z
_MM = 1e-3


@cache
def official_schema(name: str) -> dict[str, Any]:
    """The JSON schema of a Foxglove message type (``foxglove.Log`` ...), as @foxglove/schemas publishes it."""
    schema: dict[str, Any] = json.loads((_SCHEMA_DIR / f"{name}.json").read_text())
    return schema


def _time(wall_ns: int) -> dict[str, int]:
    return {"sec": wall_ns // NS_PER_S, "nsec": wall_ns % NS_PER_S}


def _xyz(v: tuple[float, float, float], scale: float = _MM) -> dict[str, float]:
    return {"x": v[0] * scale, "y": v[1] * scale, "z": v[2] * scale}


def quaternion_xyzw(R: Mat3) -> dict[str, float]:
    """A rotation matrix as Foxglove's quaternion {x, y, z, w}."""
    return dict(zip("wxyz", quaternion_from_matrix(R), strict=True))


def frame_transform(est: EstimateView, wall_ns: int) -> dict[str, Any]:
    """base → platform from the FK estimate, in metres, for Foxglove's 3D panel."""
    R = rotation_zyx(*(math.radians(x) for x in (est.alpha_deg, est.beta_deg, est.gamma_deg)))
    return {
        "timestamp": _time(wall_ns),
        "parent_frame_id": BASE_FRAME,
        "child_frame_id": PLATFORM_FRAME,
        "translation": _xyz(est.p_mm),
        "rotation": quaternion_xyzw(R),
    }


def describe(ev: Event) -> str:
    """An event in words (the Log panel's message)."""
    if isinstance(ev, StateChanged):
        faults = f" ({', '.join(k.value for k in ev.faults)})" if ev.faults else ""
        return f"state {ev.previous.value} → {ev.state.value}{faults}"
    if isinstance(ev, FaultRaised):
        where = "" if ev.leg is None else f" on leg {ev.leg + 1}"
        return f"fault {ev.kind.value}{where}: {ev.detail} ({ev.action.value})"
    if isinstance(ev, FaultCleared):
        return f"fault cleared: {ev.kind.value}" + ("" if ev.leg is None else f" on leg {ev.leg + 1}")
    if isinstance(ev, GainsEvent):
        if ev.source == GainsSource.CONFIGURED:
            return (
                f"actuator gains: the configured ones stay ({ev.detail})"
                if ev.detail
                else "actuator gains: the configured ones stay"
            )
        where = "" if ev.leg is None else f" of leg {ev.leg + 1}"
        return f"actuator gains{where} {ev.source.value}: kp {ev.kp:g} N/m, ki {ev.ki:g} N/(m·s), kd {ev.kd:g} N·s/m"
    assert isinstance(ev, SetpointEvent)
    return f"setpoint {ev.kind.value}: {ev.detail}" if ev.detail else f"setpoint {ev.kind.value}"


def log_message(ev: Event, wall_ns: int) -> dict[str, Any]:
    return {
        "timestamp": _time(wall_ns),
        "level": _LOG_LEVEL[severity(ev)],
        "message": describe(ev),
        "name": f"tvc.{ev.event.value}",
        "file": "",
        "line": 0,
    }


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def leg_color(actuator: ActuatorView, force_full_scale_n: float) -> dict[str, float]:
    """Grey idle, green → red with |force| while enabled, amber holding, red fault or e-stop, faint unheard."""
    if not actuator.heard or actuator.state is None:
        return _rgba(0.3, 0.3, 0.3, 0.4)
    if actuator.state in (FirmwareState.FAULT, FirmwareState.ESTOP):
        return _rgba(0.9, 0.1, 0.1)
    if actuator.state == FirmwareState.HOLDING:
        return _rgba(1.0, 0.7, 0.0)
    if actuator.state == FirmwareState.ENABLED:
        load = min(1.0, abs(actuator.force_n or 0.0) / force_full_scale_n)
        return _rgba(0.1 + 0.8 * load, 0.8 - 0.6 * load, 0.2)
    return _rgba(0.6, 0.6, 0.6)


def _pose(position: tuple[float, float, float] = (0.0, 0.0, 0.0), orientation: dict[str, float] = _IDENTITY) -> dict[str, Any]:
    return {"position": _xyz(position), "orientation": orientation}


def _entity(frame: str, name: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    """A scene entity without its timestamp (added per update)."""
    out: dict[str, Any] = {
        "frame_id": frame,
        "id": name,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced by the next update of the same id
        "frame_locked": True,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.get(kind, [])
    return out


def _cylinder(
    centre_mm: tuple[float, float, float], diameter_mm: float, height_mm: float, color: dict[str, float]
) -> dict[str, Any]:
    return {
        "pose": _pose(centre_mm),
        "size": {"x": diameter_mm * _MM, "y": diameter_mm * _MM, "z": height_mm * _MM},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": color,
    }


class SceneBuilder:
    """The thruster's 3D scene for one configuration (sizes from the geometry and the duct)."""

    PLATE_MM = 6.0  # plate thickness, for the picture only
    LEG_MM = 14.0  # drawn leg thickness

    def __init__(self, cfg: Config) -> None:
        self.kin = Kinematics(cfg.geometry)
        self.force_full_scale_n = cfg.sim.force_limit_n
        self.duct_length_mm = cfg.duct.reference_length_m * 1000.0
        self.duct_diameter_mm = cfg.duct.reference_area_m2 / cfg.duct.reference_length_m * 1000.0  # area = diameter x chord
        self.duct_centre_mm = cfg.duct.center_of_pressure_mm

        kin, d = self.kin, self.duct_diameter_mm
        # the plates, the duct and the arrow never change shape: built once, stamped per update
        self._base = _entity(
            BASE_FRAME,
            "base",
            cylinders=[_cylinder((0.0, 0.0, -self.PLATE_MM / 2), 2.3 * kin.r1_mm, self.PLATE_MM, _rgba(0.45, 0.5, 0.55))],
        )
        self._platform = _entity(
            PLATFORM_FRAME,
            "platform",
            cylinders=[
                _cylinder((0.0, 0.0, self.PLATE_MM / 2), 2.3 * kin.r2_mm, self.PLATE_MM, _rgba(0.55, 0.6, 0.65)),
                _cylinder((0.0, 0.0, self.duct_centre_mm), d, self.duct_length_mm, _rgba(0.2, 0.45, 0.8, 0.45)),
            ],
            arrows=[
                {
                    "pose": _pose((0.0, 0.0, self.duct_centre_mm), _X_TO_Z),
                    "shaft_length": 1.2 * d * _MM,
                    "shaft_diameter": 0.08 * d * _MM,
                    "head_length": 0.3 * d * _MM,
                    "head_diameter": 0.2 * d * _MM,
                    "color": _rgba(1.0, 0.35, 0.1),
                }
            ],
        )
        self._base_joints = tuple(_xyz(b) for b in kin.b_mm)

    def scene(self, status: TickStatus, wall_ns: int) -> dict[str, Any] | None:
        """A ``foxglove.SceneUpdate``; None without an estimate (the legs' far ends are not known)."""
        est = status.estimate
        if est is None:
            return None
        pose = self.kin.inverse(math.radians(est.alpha_deg), math.radians(est.beta_deg), est.p_mm[2])
        t = _time(wall_ns)
        legs = _entity(
            BASE_FRAME,
            "legs",
            lines=[
                {
                    "type": _LINE_STRIP,
                    "pose": _pose(),
                    "thickness": self.LEG_MM * _MM,
                    "scale_invariant": False,
                    "points": [self._base_joints[i], _xyz(pose.joints_mm[i])],
                    "color": leg_color(status.actuators[i], self.force_full_scale_n),
                    "colors": [],
                    "indices": [],
                }
                for i in range(3)
            ],
        )
        legs["metadata"] = [
            {"key": f"leg{i + 1}", "value": a.state.name if a.state is not None else "unheard"}
            for i, a in enumerate(status.actuators)
        ]
        entities = [{**self._base, "timestamp": t}, {**legs, "timestamp": t}, {**self._platform, "timestamp": t}]
        return {"deletions": [], "entities": entities}
