"""The field-tunable parameters' store: the values in force, their JSON state file, the handoff to the loop.

Any thread (the MAVLink parameter protocol) sets and reads values under a brief lock; the control loop picks
changes up between ticks through ``take_control`` and ``take_tilt_max``. Accepted values are written to the state
file (atomically: a temporary file, then a rename) and override the configuration at the next start. Names,
ranges and the float32 comparison are ``tvc.control.params``'s.
"""

from __future__ import annotations

import json
import math
import os
import threading
from pathlib import Path
from typing import Any

from msgspec.structs import replace

from tvc.config import ControlConfig
from tvc.control.params import BY_NAME, PARAMS, wire_float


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
