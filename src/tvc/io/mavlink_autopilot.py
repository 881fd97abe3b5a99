"""A scripted autopilot on MAVLink, as ArduSub's mount driver behaves towards a gimbal device (the demo's).

It sends its heartbeat at 1 Hz, asks for GIMBAL_DEVICE_INFORMATION (REQUEST_MESSAGE 283) once a second
until it arrives, then streams GIMBAL_DEVICE_SET_ATTITUDE at 50 Hz from a ``ScriptedSource``: the tilt
(α, β) of the script as the gimbal's (yaw, pitch) of the default mounting. A 'silence' step sends nothing.
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mav

from tvc.control.setpoint import ScriptedSource
from tvc.io.mavlink.shim import mavlink2_connection
from tvc.io.worker import Worker
from tvc.mechanism.spatial import quaternion_from_euler

SEND_PERIOD_S = 0.02  # ArduPilot's mount update: 50 Hz
REQUEST_PERIOD_S = 1.0


class ScriptedAutopilot(Worker):
    thread_name = "autopilot"

    def __init__(self, port: int, source: ScriptedSource, time_scale: float = 1.0) -> None:
        super().__init__()
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", 1, 1)
        self.source = source
        self.time_scale = time_scale
        self.info: mav.MAVLink_gimbal_device_information_message | None = None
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
            now = time.monotonic()
            if now - last_hb >= 1.0:
                last_hb = now
                self.c.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)
            if self.info is None and now - last_req >= REQUEST_PERIOD_S:
                last_req = now
                self.c.mav.command_long_send(1, 154, mav.MAV_CMD_REQUEST_MESSAGE, 0, 283, 0, 0, 0, 0, 0, 0)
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
        q = quaternion_from_euler(0.0, sp.beta_rad, sp.alpha_rad)
        self.c.mav.gimbal_device_set_attitude_send(1, 154, 0, list(q), math.nan, math.nan, math.nan)

    def _receive(self, until_s: float) -> None:
        while (remaining := until_s - time.monotonic()) > 0:
            m = self.c.recv_match(blocking=True, timeout=remaining)
            if m is None:
                continue
            kind = m.get_type()
            if kind == "GIMBAL_DEVICE_INFORMATION":
                self.info = m
            elif kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                self.status_count += 1
                self.last_failure = m.failure_flags

    def _after_stop(self) -> None:
        self.c.close()
