"""Actuator health, pure: which faults are active this tick, and why.

Inputs are the newest feedback and heartbeat of each actuator with their arrival times; the service state
machine (``tvc.control.tick``) acts on the faults found. The faults, their conditions and their default
actions are tabled once, in docs/faults.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeAlias, TypeVar

from tvc.config import ControlConfig, LimitsConfig
from tvc.control.status import Fault
from tvc.faults import FaultKind
from tvc.frozen import quick_init
from tvc.protocol.codec import FAULT_CLASS, Feedback, FirmwareState, Heartbeat
from tvc.units import NS_PER_S

STROKE_TOLERANCE_MM = 0.5
# the firmware drives the motor in both: HOLDING is its command watchdog's trip, which a stalled driver's gaps of
# more than control.actuator_watchdog_ms cause and its next target ends; a jammed leg stays jammed through them
_DRIVING = (FirmwareState.ENABLED, FirmwareState.HOLDING)
TRACKING_PROGRESS_MM = 1.0  # a leg far from its target that moved less than this in ``tracking_time_s`` is stuck

_T = TypeVar("_T")
Legs: TypeAlias = tuple[_T | None, _T | None, _T | None]  # one per leg; None: not heard yet


@quick_init
@dataclass(frozen=True, kw_only=True)
class LegFeedback(Feedback):
    """A feedback frame as heard."""

    stamp_ns: int  # monotonic arrival
    frame_ns: int = 0  # the bus's receive time of the frame (kernel timestamp); for rates between frames


@quick_init
@dataclass(frozen=True, kw_only=True)
class LegHeartbeat(Heartbeat):
    """A heartbeat frame as heard."""

    stamp_ns: int  # monotonic arrival


@dataclass
class _LegWatch:
    last_stamp_ns: int = -1
    last_frame_ns: int = -1
    last_length_mm: float | None = None
    frozen_since_ns: int | None = None
    jump_until_ns: int = 0
    behind_since_ns: int | None = None  # the leg far from its target since (``leg_tracking``) ...
    behind_from_mm: float = 0.0  # ... and where it was then
    not_following: bool = False  # ``leg_tracking`` raised: it stays while the leg is far from its target


@dataclass
class Health:
    control: ControlConfig
    limits: LimitsConfig
    legs: list[_LegWatch] = field(default_factory=lambda: [_LegWatch(), _LegWatch(), _LegWatch()])
    started_ns: int | None = None

    def assess(
        self,
        now_ns: int,
        feedback: tuple[LegFeedback | None, ...],
        heartbeat: tuple[LegHeartbeat | None, ...],
        targets_mm: tuple[float, float, float] | None,
        tracked_mm: tuple[float, float, float] | None = None,
    ) -> list[Fault]:
        """``targets_mm``: the last targets (the sensor-stuck check); ``tracked_mm``: the kinematic targets sent the
        tick before, None when none were (the leg-tracking check)."""
        c = self.control
        faults: list[Fault] = []
        if self.started_ns is None:
            self.started_ns = now_ns
        booting = now_ns - self.started_ns < c.startup_timeout_s * NS_PER_S
        for i in range(3):
            fb, hb, w = feedback[i], heartbeat[i], self.legs[i]
            fresh = fb is not None and now_ns - fb.stamp_ns <= c.feedback_timeout_s * NS_PER_S
            if (fb is None or hb is None) and booting:
                pass
            elif fb is None and hb is None:
                faults.append(Fault(FaultKind.SILENT, i, f"not heard within {c.startup_timeout_s:g} s of start"))
            elif not fresh:
                faults.append(
                    Fault(
                        FaultKind.SILENT,
                        i,
                        "no feedback" if fb is None else f"no feedback for {(now_ns - fb.stamp_ns) / 1e6:.0f} ms",
                    )
                )
            elif hb is None or now_ns - hb.stamp_ns > c.heartbeat_timeout_s * NS_PER_S:
                faults.append(
                    Fault(
                        FaultKind.SILENT,
                        i,
                        "no heartbeat" if hb is None else f"no heartbeat for {(now_ns - hb.stamp_ns) / 1e6:.0f} ms",
                    )
                )
            if hb is not None and (hb.state == FirmwareState.FAULT or hb.error_flags & FAULT_CLASS):
                faults.append(Fault(FaultKind.ACTUATOR_FAULT, i, f"firmware {hb.state.name}, errors {hb.error_flags!r}"))
            elif fb is not None and fb.state == FirmwareState.FAULT:
                faults.append(Fault(FaultKind.ACTUATOR_FAULT, i, "firmware FAULT"))
            if fb is None:
                continue
            L = fb.length_mm
            if not self.limits.stroke_min_mm - STROKE_TOLERANCE_MM <= L <= self.limits.stroke_max_mm + STROKE_TOLERANCE_MM:
                faults.append(
                    Fault(
                        FaultKind.OUT_OF_STROKE,
                        i,
                        f"length {L:.3f} mm outside [{self.limits.stroke_min_mm}, {self.limits.stroke_max_mm}] mm",
                    )
                )
            if fb.stamp_ns != w.last_stamp_ns:
                # a real leg moves at most about twice its target speed: frames that arrive late or bunched
                # are allowed the travel of the time between them
                frame_ns = fb.frame_ns or fb.stamp_ns
                dt_s = max(0.0, (frame_ns - w.last_frame_ns) / NS_PER_S) if w.last_frame_ns >= 0 else 0.0
                w.last_frame_ns = frame_ns
                allowed = c.max_leg_jump_mm + 2.0 * c.leg_speed_max_mm_s * dt_s
                if w.last_length_mm is not None and abs(L - w.last_length_mm) > allowed:
                    w.jump_until_ns = now_ns + int(c.stuck_time_s * NS_PER_S)
                if w.last_length_mm is None or w.last_length_mm != L:
                    w.frozen_since_ns = None
                elif w.frozen_since_ns is None:
                    w.frozen_since_ns = fb.stamp_ns
                w.last_stamp_ns, w.last_length_mm = fb.stamp_ns, L
            if now_ns < w.jump_until_ns:
                faults.append(Fault(FaultKind.SENSOR_JUMP, i, f"length jumped by more than {c.max_leg_jump_mm} mm"))
            if (
                w.frozen_since_ns is not None
                and targets_mm is not None
                and not math.isnan(targets_mm[i])
                and now_ns - w.frozen_since_ns > c.stuck_time_s * NS_PER_S
                and abs(targets_mm[i] - L) > c.stuck_error_mm
            ):
                faults.append(Fault(FaultKind.SENSOR_STUCK, i, f"reading frozen at {L:.3f} mm, target {targets_mm[i]:.3f} mm"))
            self._tracking(now_ns, i, fb, fresh, tracked_mm, faults)
        return faults

    def _tracking(
        self,
        now_ns: int,
        i: int,
        fb: LegFeedback,
        fresh: bool,
        tracked_mm: tuple[float, float, float] | None,
        faults: list[Fault],
    ) -> None:
        """An enabled leg (ENABLED or HOLDING), heard, more than ``tracking_error_mm`` from its kinematic target
        all ``tracking_time_s`` long, and it moved less than ``TRACKING_PROGRESS_MM`` meanwhile: it does not
        follow; the fault then stays while the leg is that far. A leg that lags a fast target is far from it too,
        but moves. The firmware's own jam check needs its force saturated, which a moving target can keep it from
        (the error changes sign before the integral gets there). Only the net travel counts: a leg swinging back
        to where it was in a window has not moved."""
        c, w = self.control, self.legs[i]
        error = math.nan if tracked_mm is None else tracked_mm[i] - fb.length_mm
        if not (fresh and fb.state in _DRIVING and abs(error) > c.tracking_error_mm):
            w.behind_since_ns, w.not_following = None, False
            return
        if not w.not_following:
            if w.behind_since_ns is not None and now_ns - w.behind_since_ns < c.tracking_time_s * NS_PER_S:
                return  # far from its target, for less than a window yet
            if w.behind_since_ns is None or abs(fb.length_mm - w.behind_from_mm) >= TRACKING_PROGRESS_MM:
                w.behind_since_ns, w.behind_from_mm = now_ns, fb.length_mm  # far, but it moves: a new window
                return
            w.not_following = True
        faults.append(Fault(FaultKind.LEG_TRACKING, i, f"leg {i + 1} is {abs(error):.1f} mm off its target"))
