"""STATUSTEXT policy: what the device tells a pilot, and how often.

- the setpoint link: "TVC setpoints received" (the first), "TVC no setpoint for 1s: neutral" when lost,
  "TVC setpoints resumed" when it returns (info / warning);
- a warning for each fault of ``FAULT_TEXT`` as it is raised (one that clears is not texted);
- "TVC earth-frame yaw refused: no vehicle attitude" the first time, then at most every 5 s.
Texts are ASCII, within MAVLink's 50 characters, to every peer.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from tvc.control.status import Fault, TickStatus
from tvc.faults import FaultKind
from tvc.io.mavlink.backend import Backend

FAULT_TEXT = {  # + the detail, within 50 chars: the faults about the thruster's condition, which a pilot should read
    FaultKind.DUCT_FOULING: "TVC duct fouled",
    FaultKind.LEG_FRICTION: "TVC friction",
    FaultKind.LEG_TRACKING: "TVC not following",
    FaultKind.ADAPTER_DEAD: "TVC adapter dead",
    FaultKind.ADAPTER_WEDGED: "TVC adapter wedged",
}
EARTH_FRAME_TEXT_INTERVAL_S = 5.0


def text_for(f: Fault) -> str:
    """A fault as a STATUSTEXT: its name and its detail, ASCII, within MAVLink's 50 characters."""
    return f"{FAULT_TEXT[f.kind]}: {f.detail}".encode("ascii", "replace").decode()[:50]


class StatusText:
    def __init__(self, backend: Backend) -> None:
        self.b = backend
        self._was_fresh = False
        self._ever_fresh = False
        self._texted_faults: frozenset[tuple[FaultKind, int | None]] = frozenset()
        self._earth_text_ns: int | None = None

    def send(self, severity: int, text: str) -> None:
        self.b.send(lambda: self.b.mav.statustext_send(severity, text.encode()[:50]))

    def update(self, status: TickStatus | None) -> None:
        """Once a cycle: the setpoint link's changes and the faults newly raised."""
        self._link(status)
        self._faults(status)

    def _link(self, status: TickStatus | None) -> None:
        fresh = status is not None and status.setpoint_fresh
        if fresh == self._was_fresh:
            return
        self._was_fresh = fresh
        origin = status.setpoint.origin if status is not None and status.setpoint is not None else "?"
        cfg = self.b.cfg.control
        if fresh:
            text = "TVC setpoints resumed" if self._ever_fresh else "TVC setpoints received"
            self._ever_fresh = True
        else:
            timeout_s = cfg.setpoint_timeout_s if status is None else status.setpoint_timeout_s
            text = f"TVC no setpoint for {timeout_s:g}s: {cfg.fault_actions.setpoint_timeout.value}"
        self.b.log.event("setpoint_link", fresh=fresh, origin=origin)
        self.send(mavlink2.MAV_SEVERITY_INFO if fresh else mavlink2.MAV_SEVERITY_WARNING, text)

    def _faults(self, status: TickStatus | None) -> None:
        if status is None:
            return
        found = [f for f in status.faults if f.kind in FAULT_TEXT]
        active = frozenset((f.kind, f.leg) for f in found)
        for f in found:
            if (f.kind, f.leg) not in self._texted_faults:
                self.b.log.event("fault_text", kind=f.kind.value, leg=f.leg, detail=f.detail)
                self.send(mavlink2.MAV_SEVERITY_WARNING, text_for(f))
        self._texted_faults = active

    def earth_frame_refused(self, now_ns: int) -> None:
        if self._earth_text_ns is None or now_ns - self._earth_text_ns >= EARTH_FRAME_TEXT_INTERVAL_S * 1e9:
            self._earth_text_ns = now_ns
            self.send(mavlink2.MAV_SEVERITY_WARNING, "TVC earth-frame yaw refused: no vehicle attitude")
