"""The I/O ends of ``tvc demo``, kept minimal: no production path imports this module.

Only ``tvc.io`` may import pymavlink and zenoh (the layer contract), so what the demo's tools need of them is
here and nothing more: the autopilot's end of a MAVLink link (``AutopilotLink``: send a heartbeat, a request for
GIMBAL_DEVICE_INFORMATION, a setpoint; receive what the device says as typed records) and a Zenoh router on
loopback that counts what is published (``LoopbackRouter``). The demo's behaviour (the scripted autopilot, the
flight) is ``tvc.tools.demo_autopilot`` and ``tvc.tools.demo_flight``.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass

import zenoh
from pymavlink.dialects.v20 import common as mav

from tvc.io.mavlink.shim import mavlink2_connection

GIMBAL = (1, 154)


@dataclass(frozen=True, slots=True)
class GimbalInformation:
    """GIMBAL_DEVICE_INFORMATION's reach (rad)."""

    pitch_min: float
    pitch_max: float
    yaw_min: float
    yaw_max: float


@dataclass(frozen=True, slots=True)
class GimbalReport:
    """What the device said: its information, a STATUSTEXT or an attitude status (with its failure flags)."""

    information: GimbalInformation | None = None
    text: str | None = None
    failure_flags: int | None = None


class AutopilotLink:
    """An autopilot (system 1, component 1) sending to the gimbal device at ``udpout:127.0.0.1:port``."""

    def __init__(self, port: int) -> None:
        self.c = mavlink2_connection(f"udpout:127.0.0.1:{port}", 1, 1)

    def heartbeat(self) -> None:
        self.c.mav.heartbeat_send(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE)

    def request_information(self) -> None:
        self.c.mav.command_long_send(
            *GIMBAL, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION, 0, 0, 0, 0, 0, 0
        )

    def set_attitude(self, q: tuple[float, float, float, float]) -> None:
        """An angle-mode setpoint (rates NaN), vehicle-frame yaw."""
        self.c.mav.gimbal_device_set_attitude_send(*GIMBAL, 0, list(q), math.nan, math.nan, math.nan)

    def receive(self, timeout_s: float) -> GimbalReport | None:
        """The next thing the device said that the demo reads, or None within ``timeout_s``."""
        m = self.c.recv_match(blocking=True, timeout=timeout_s)
        if m is None:
            return None
        kind = m.get_type()
        if kind == "GIMBAL_DEVICE_INFORMATION":
            return GimbalReport(information=GimbalInformation(m.pitch_min, m.pitch_max, m.yaw_min, m.yaw_max))
        if kind == "STATUSTEXT":
            return GimbalReport(text=m.text)
        if kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            return GimbalReport(failure_flags=int(m.failure_flags))
        return GimbalReport()

    def close(self) -> None:
        self.c.close()


class LoopbackRouter:
    """A Zenoh router on loopback in this process (multicast scouting off), with a client that counts every
    sample below ``key_prefix`` (the demo's view of what was published)."""

    def __init__(self, port: int, key_prefix: str = "auv/tvc") -> None:
        c = zenoh.Config()
        c.insert_json5("mode", '"router"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.session = zenoh.open(c)
        sc = zenoh.Config()
        sc.insert_json5("mode", '"client"')
        sc.insert_json5("scouting/multicast/enabled", "false")
        sc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        self.client = zenoh.open(sc)
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self.sub = self.client.declare_subscriber(f"{key_prefix}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            key = str(sample.key_expr)
            self.counts[key] = self.counts.get(key, 0) + 1

    def close(self) -> None:
        self.sub.undeclare()
        self.client.close()
        self.session.close()
