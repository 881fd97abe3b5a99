"""A scripted autopilot on MAVLink, as ArduSub's mount driver behaves towards a gimbal device (the demo's).

It sends its heartbeat at 1 Hz, asks for GIMBAL_DEVICE_INFORMATION (REQUEST_MESSAGE 283) once a second
until it arrives, then streams GIMBAL_DEVICE_SET_ATTITUDE at 50 Hz from a ``ScriptedSource``: the tilt
(α, β) of the script as the gimbal's (yaw, pitch) of the default mounting. A 'silence' step sends nothing.
Its MAVLink end is ``tvc.io.demo_links.AutopilotLink`` (only ``tvc.io`` imports pymavlink).
"""

from __future__ import annotations

import math
import time

from tvc.control.setpoint import ScriptedSource
from tvc.io.demo_links import AutopilotLink, GimbalInformation
from tvc.io.worker import Worker
from tvc.mechanism.spatial import quaternion_from_euler

SEND_PERIOD_S = 0.02  # ArduPilot's mount update: 50 Hz
REQUEST_PERIOD_S = 1.0


class ScriptedAutopilot(Worker):
    thread_name = "autopilot"

    def __init__(self, port: int, source: ScriptedSource, time_scale: float = 1.0) -> None:
        super().__init__()
        self.link = AutopilotLink(port)
        self.source = source
        self.time_scale = time_scale
        self.info: GimbalInformation | None = None
        self.texts: list[str] = []
        self.status_count = 0
        self.last_failure = 0
        self.phase = "discovery"
        self.started_s = 0.0

    @property
    def done(self) -> bool:
        return self._stop.is_set()

    @property
    def duration_s(self) -> float:
        return self.source.duration_s * self.time_scale

    def _run(self) -> None:
        last_hb = last_req = -math.inf
        while not self._stop.is_set():
            self._beat()
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self.link.heartbeat()
            if self.info is None and now - last_req >= REQUEST_PERIOD_S:
                last_req = now
                self.link.request_information()
            if self.info is not None:
                self._command(now)
            self._receive(time.monotonic() + SEND_PERIOD_S)

    def _command(self, now: float) -> None:
        if not self.started_s:
            self.started_s = now
        t_s = (now - self.started_s) / self.time_scale
        step = self.source.step_at(t_s)
        if step is None:
            self.phase = "finished"
            self._stop.set()
            return
        self.phase = step.name or step.kind
        sp = self.source.at(t_s, 0)
        if sp is None:
            return
        self.link.set_attitude(quaternion_from_euler(0.0, sp.beta_rad, sp.alpha_rad))

    def _receive(self, until_s: float) -> None:
        while (remaining := until_s - time.monotonic()) > 0:
            r = self.link.receive(remaining)
            if r is None:
                continue
            if r.information is not None:
                self.info = r.information
            elif r.text is not None:
                self.texts.append(r.text)
            elif r.failure_flags is not None:
                self.status_count += 1
                self.last_failure = r.failure_flags

    def _after_stop(self) -> None:
        self.link.close()
