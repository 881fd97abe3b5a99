"""Field-tunable parameters, pure: names, ranges, the float32 of the wire (the store with its state file is
``tvc.io.param_store``).

The MAVLink parameter protocol serves exactly this list. Each parameter names its configuration key; its
range, unit, meaning and default are that key's declaration in ``tvc.config`` (one range for the file and the
field: a vehicle never boots with a value its ground station cannot set back). A value outside its range is
refused (the current one stays). The bounds are compared as MAVLink carries values, in float32: a value whose
float32 is a bound's float32 is that bound (float32(0.01) < 0.01 is the documented minimum 0.01). Accepted
values are written to a JSON state file and override the configuration at the next start
(``tvc.io.param_store.ParamStore``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from tvc.config import Setting, setting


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
