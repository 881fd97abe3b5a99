"""Field-tunable parameters, pure apart from the state file: names, ranges, validation, persistence.

The MAVLink parameter protocol serves exactly this list. Each parameter names its configuration key; its
range, unit, meaning and default are that key's declaration in ``tvc.config`` (one range for the file and the
field: a vehicle never boots with a value its ground station cannot set back). A value outside its range is
refused (the current one stays). The bounds are compared as MAVLink carries values, in float32: a value whose
float32 is a bound's float32 is that bound (float32(0.01) < 0.01 is the documented minimum 0.01). Accepted
values are written to a JSON state file and override the configuration at the next start. The control loop
picks changes up between ticks through ``ParamStore.take_control``.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from msgspec.structs import replace

from tvc.config import ControlConfig, Setting, setting


@dataclass(frozen=True)
class ParamDef:
    name: str  # MAVLink param_id, at most 16 characters
    config_key: str  # the dotted configuration key it tunes: "control.kp"

    @property
    def declared(self) -> Setting:
        return setting(self.config_key)

    @property
    def section(self) -> str:  # "control", "mavlink" or "limits"
        return self.config_key.rpartition(".")[0]

    @property
    def key(self) -> str:
        return self.config_key.rpartition(".")[2]

    @property
    def lo(self) -> float:
        return _number(self.declared.lo, self.config_key)

    @property
    def hi(self) -> float:
        return _number(self.declared.hi, self.config_key)

    @property
    def unit(self) -> str:
        return self.declared.unit

    @property
    def description(self) -> str:
        return self.declared.description

    @property
    def default(self) -> float:
        return _number(self.declared.default, self.config_key)


def _number(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{key}: a MAVLink parameter tunes a number with a range, not {value!r}")
    return float(value)


PARAMS: tuple[ParamDef, ...] = (
    ParamDef("TVC_KP", "control.kp"),
    ParamDef("TVC_KI", "control.ki"),
    ParamDef("TVC_KD", "control.kd"),
    ParamDef("TVC_CORR_MAX", "control.correction_max_deg"),
    ParamDef("TVC_RATE_MAX", "control.tilt_rate_max_deg_s"),
    ParamDef("TVC_ACC_MAX", "control.tilt_accel_max_deg_s2"),
    ParamDef("TVC_LEG_SPD", "control.leg_speed_max_mm_s"),
    ParamDef("TVC_SP_TMO", "control.setpoint_timeout_s"),
    ParamDef("TVC_FB_TMO", "control.feedback_timeout_s"),
    ParamDef("TVC_ATT_HZ", "mavlink.status_rate_hz"),
    ParamDef("TVC_TILT_MAX", "limits.tilt_max_deg"),  # at most the configured limit: the field narrows it, never widens it
)
BY_NAME = {p.name: p for p in PARAMS}


def wire_float(value: float) -> float:
    """``value`` as the parameter protocol carries it (IEEE float32, rounded to nearest)."""
    result: float = struct.unpack("<f", struct.pack("<f", value))[0]
    return result


assert all(len(p.name) <= 16 and p.lo <= p.default <= p.hi for p in PARAMS)


class ParamStore:
    def __init__(
        self, control: ControlConfig, status_rate_hz: float, state_file: Path | None, tilt_max_deg: float = 45.0
    ) -> None:
        self._lock = threading.Lock()
        self.state_file = state_file
        self._hi = {"TVC_TILT_MAX": tilt_max_deg}  # the configured mechanical limit bounds the field's
        initial = {"mavlink": status_rate_hz, "limits": tilt_max_deg}
        self.values: dict[str, float] = {}
        for p in PARAMS:
            self.values[p.name] = float(getattr(control, p.key)) if p.section == "control" else initial[p.section]
        self.load_errors: list[str] = []
        self._load()
        self._control = control
        self._pending: ControlConfig | None = self._apply(control)
        self._pending_tilt: float | None = self.values["TVC_TILT_MAX"]

    def range(self, name: str) -> tuple[float, float]:
        p = BY_NAME[name]
        return p.lo, min(p.hi, self._hi.get(name, p.hi))

    def _accepts(self, name: str, value: object) -> bool:
        if name not in BY_NAME or isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        lo, hi = self.range(name)
        return min(lo, wire_float(lo)) <= value <= max(hi, wire_float(hi))

    def _on_range(self, name: str, value: float) -> float:
        """An accepted value, a bound where float32 could not tell it from that bound."""
        lo, hi = self.range(name)
        for bound in (lo, hi):
            if wire_float(value) == wire_float(bound):
                return bound
        return float(value)

    def _load(self) -> None:
        if self.state_file is None or not self.state_file.exists():
            return
        try:
            saved = json.loads(self.state_file.read_text())
        except (OSError, ValueError) as exc:
            self.load_errors.append(f"{self.state_file}: {exc}")
            return
        for name, value in saved.items() if isinstance(saved, dict) else ():
            if not self._accepts(name, value):
                self.load_errors.append(f"{self.state_file}: ignored {name}={value!r}")
                continue
            self.values[name] = self._on_range(name, value)

    def _apply(self, control: ControlConfig) -> ControlConfig:
        tuned: dict[str, Any] = {p.key: self.values[p.name] for p in PARAMS if p.section == "control"}
        return replace(control, **tuned)

    def names(self) -> list[str]:
        return [p.name for p in PARAMS]

    def get(self, name: str) -> float | None:
        with self._lock:
            return self.values.get(name)

    def set(self, name: str, value: float) -> tuple[bool, str]:
        """(accepted, reason). A refused value leaves the current one in force."""
        p = BY_NAME.get(name)
        if p is None:
            return False, "unknown"
        if not self._accepts(name, value):
            lo, hi = self.range(name)
            return False, f"out of range [{lo}, {hi}]"
        value = self._on_range(name, value)
        with self._lock:
            self.values[name] = value
            if p.section == "control":
                self._pending = self._apply(self._control)
            elif p.section == "limits":
                self._pending_tilt = value
            self._save()
        return True, "ok"

    def _save(self) -> None:
        if self.state_file is None:
            return
        tmp = self.state_file.with_suffix(".tmp")
        self.state_file.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(self.values, indent=1, sort_keys=True))
        os.replace(tmp, self.state_file)

    def take_tilt_max(self) -> float | None:
        """The tuned tilt limit (deg), once after each change (the loop applies it)."""
        with self._lock:
            pending, self._pending_tilt = self._pending_tilt, None
            return pending

    def take_control(self) -> ControlConfig | None:
        """The control section with the tuned values, once after each change (the loop applies it)."""
        with self._lock:
            pending, self._pending = self._pending, None
            return pending
