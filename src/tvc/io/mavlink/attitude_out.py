"""The gimbal's attitude out, and what it says about itself: HEARTBEAT, GIMBAL_DEVICE_INFORMATION and
GIMBAL_DEVICE_ATTITUDE_STATUS.

- HEARTBEAT as MAV_TYPE_GIMBAL, system_status from the service state.
- GIMBAL_DEVICE_INFORMATION: the reach along each axis (within the tilt limit in force) as min/max, the version.
- GIMBAL_DEVICE_ATTITUDE_STATUS broadcast (target 0/0), from the FK estimate (none before the first one), yaw in
  the vehicle frame, failure flags from the faults and the limiter. delta_yaw and delta_yaw_velocity are the
  vehicle's heading and yaw rate while AUTOPILOT_STATE_FOR_GIMBAL_DEVICE is fresh, else NaN ("NaN if unknown",
  common.xml); every other field is finite.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

import tvc
from tvc.config import Config
from tvc.control.status import LimitedView, ServiceState, TickStatus
from tvc.faults import FaultAction, FaultKind
from tvc.io.mavlink.attitude_in import FLAG_YAW_IN_VEHICLE_FRAME, VehicleState
from tvc.io.mavlink.backend import Backend, finite
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.spatial import quaternion_from_euler
from tvc.mechanism.workspace import Workspace

FAIL_AT_PITCH_LIMIT: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_AT_PITCH_LIMIT
FAIL_AT_YAW_LIMIT: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_AT_YAW_LIMIT
FAIL_ENCODER: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_ENCODER_ERROR
FAIL_MOTOR: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR
FAIL_SOFTWARE: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
FAIL_COMMS: int = mavlink2.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR
CAPS: int = (
    mavlink2.GIMBAL_DEVICE_CAP_FLAGS_HAS_RETRACT
    | mavlink2.GIMBAL_DEVICE_CAP_FLAGS_HAS_NEUTRAL
    | mavlink2.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS
    | mavlink2.GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_AXIS
)
FAULT_FLAGS = {
    FaultKind.SILENT: FAIL_COMMS,
    FaultKind.BUS_ERROR: FAIL_COMMS,
    FaultKind.ACTUATOR_FAULT: FAIL_MOTOR,
    FaultKind.SENSOR_JUMP: FAIL_ENCODER,
    FaultKind.SENSOR_STUCK: FAIL_ENCODER,
    FaultKind.LEG_TRACKING: FAIL_MOTOR,
    FaultKind.OUT_OF_STROKE: FAIL_ENCODER,
    FaultKind.FK_FAILURE: FAIL_SOFTWARE,
    # the load monitor's findings: something the motors work against (a rope in the duct, a leg's friction). Reported
    # only (their action ``report``), they set no flag ArduPilot counts as critical unless
    # ``mavlink.load_findings_block_arming`` says so, or their action holds or disables the thruster (``load_fault_flags``)
    FaultKind.DUCT_FOULING: FAIL_MOTOR,
    FaultKind.LEG_FRICTION: FAIL_MOTOR,
    # an adapter's fault is no gimbal failure (a dead recorder must not fail ArduPilot's pre-arm check): a STATUSTEXT
    # says it; a critical one ends in a service restart by systemd's watchdog
    FaultKind.ADAPTER_DEAD: 0,
    FaultKind.ADAPTER_WEDGED: 0,
}
_SYSTEM_STATUS = {
    ServiceState.WAITING: mavlink2.MAV_STATE_BOOT,
    ServiceState.ENABLING: mavlink2.MAV_STATE_BOOT,
    ServiceState.HOLD: mavlink2.MAV_STATE_CRITICAL,
    ServiceState.DISABLED: mavlink2.MAV_STATE_CRITICAL,
    ServiceState.ESTOP: mavlink2.MAV_STATE_EMERGENCY,
    ServiceState.STOPPING: mavlink2.MAV_STATE_POWEROFF,
    ServiceState.STOPPED: mavlink2.MAV_STATE_POWEROFF,
}
_AXIS_SHARE = 0.25  # AT_*_LIMIT: an axis cut by at least this share of the most-cut axis


def load_fault_flags(cfg: Config) -> dict[FaultKind, int]:
    """The failure flags of the load monitor's findings: none (a STATUSTEXT and the records only: ArduPilot's mount
    stays healthy, arming is not refused) while their action is ``report``, MOTOR_ERROR (the mount "not healthy",
    arming refused) with ``mavlink.load_findings_block_arming`` or an action that holds or disables."""
    block = cfg.mavlink.load_findings_block_arming
    actions = cfg.control.fault_actions
    return {
        k: FAULT_FLAGS[k] if block or actions.for_kind(k) != FaultAction.REPORT else 0
        for k in (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)
    }


def mavlink_version(version: str) -> int:
    """A version string as GIMBAL_DEVICE_INFORMATION's firmware_version/hardware_version carry it:
    major in bits 0-7, minor 8-15, patch 16-23, dev 24-31 (``0.1.0`` → 0x00000100; ``1.2.3.dev4`` → 0x04030201)."""
    parts = [int("".join(c for c in p if c.isdigit()) or 0) for p in version.split(".")[:4]]
    parts += [0] * (4 - len(parts))
    return sum(min(v, 255) << (8 * i) for i, v in enumerate(parts))


class AttitudeOut:
    def __init__(self, backend: Backend, gimbal_map: GimbalMap, workspace: Workspace, vehicle: VehicleState) -> None:
        self.b = backend
        self.map = gimbal_map
        self.ws = workspace
        self.vehicle = vehicle
        self._attitude: tuple[int, float, float] | None = None  # (monotonic ns, pitch, yaw) of the last estimate
        self._flags = FAULT_FLAGS | load_fault_flags(backend.cfg)

    def heartbeat(self, status: TickStatus | None) -> None:
        state = ServiceState.WAITING if status is None else status.state
        if status is not None and state == ServiceState.ACTIVE:
            system_status = mavlink2.MAV_STATE_ACTIVE if status.setpoint_fresh else mavlink2.MAV_STATE_STANDBY
        else:
            system_status = _SYSTEM_STATUS.get(state, mavlink2.MAV_STATE_BOOT)
        self.b.mav.heartbeat_send(mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, system_status)

    def limits(self, tilt_max_rad: float) -> dict[str, float]:
        """Pitch and yaw reach along each axis (the set is not a box: these are its extremes on the axes),
        within the tilt limit in force."""
        out = {}
        for axis in ("pitch", "yaw"):
            for sign in (1.0, -1.0):
                lo, hi = 0.0, math.radians(45.0)
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    p, y = (sign * mid, 0.0) if axis == "pitch" else (0.0, sign * mid)
                    tilt = self.map.tilt_for(p, y)
                    inside = tilt is not None and self.ws.feasible(*tilt) and math.hypot(*tilt) <= tilt_max_rad
                    lo, hi = (mid, hi) if inside else (lo, mid)
                out[f"{axis}_{'max' if sign > 0 else 'min'}"] = sign * lo
        return out

    def information(self, status: TickStatus | None) -> None:
        tilt_max_deg = self.b.cfg.limits.tilt_max_deg if status is None else status.tilt_max_deg
        lim = self.limits(math.radians(tilt_max_deg))
        version = mavlink_version(tvc.__version__)
        self.b.mav.gimbal_device_information_send(
            self.b.boot_ms(), b"tvc", b"3-RPS vectored thruster", b"", version, version, 0, CAPS, 0, 0.0, 0.0,
            lim["pitch_min"], lim["pitch_max"], lim["yaw_min"], lim["yaw_max"], 0,
        )  # fmt: skip

    def limit_flags(self, lim: LimitedView) -> int:
        """AT_PITCH_LIMIT / AT_YAW_LIMIT for the axes on which the request (angle, or integrated rate) was cut."""
        p_req, y_req = self.map.attitude_for(*(math.radians(x) for x in lim.requested_deg))
        p_lim, y_lim = self.map.attitude_for(math.radians(lim.alpha_deg), math.radians(lim.beta_deg))
        cut_pitch, cut_yaw = abs(p_req) - abs(p_lim), abs(y_req) - abs(y_lim)
        largest = max(cut_pitch, cut_yaw)
        if largest <= 1e-7:
            return FAIL_AT_PITCH_LIMIT | FAIL_AT_YAW_LIMIT  # at the limit, no axis discernible
        # the mapping couples the axes slightly: an axis counts when its cut is a fair share of the largest
        out = FAIL_AT_PITCH_LIMIT if cut_pitch > _AXIS_SHARE * largest else 0
        return out | (FAIL_AT_YAW_LIMIT if cut_yaw > _AXIS_SHARE * largest else 0)

    def failure_flags(self, status: TickStatus) -> int:
        failure = 0
        for f in status.faults:
            failure |= self._flags.get(f.kind, FAIL_SOFTWARE)
        lim = status.limited
        if lim and lim.at_limit:
            failure |= self.limit_flags(lim)
        if status.state == ServiceState.ESTOP:
            failure |= FAIL_MOTOR
        return failure

    def status(self, status: TickStatus | None) -> None:
        """Broadcast (target 0/0) as the message definition says: ArduPilot's router hands the mount driver only
        what is addressed to 0 or to the autopilot. Yaw is relative to the vehicle (YAW_IN_VEHICLE_FRAME).

        The attitude of the newest FK estimate, or of the last one while there is none (the failure flags then
        say why); nothing before the first estimate. The angular velocities are the change of the attitude
        since the previous status."""
        if status is None:
            return  # nothing measured yet: nothing to report
        est = status.estimate
        now_ns = self.b.clock()
        previous = self._attitude
        if est is not None:
            pitch, yaw = self.map.attitude_for(math.radians(est.alpha_deg), math.radians(est.beta_deg))
            if finite(pitch, yaw):
                self._attitude = (now_ns, pitch, yaw)
        if self._attitude is None:
            return
        _, pitch, yaw = self._attitude
        rate_pitch = rate_yaw = 0.0
        if previous is not None and self._attitude[0] > previous[0]:
            dt_s = (self._attitude[0] - previous[0]) / 1e9
            rate_pitch = (pitch - previous[1]) / dt_s
            rate_yaw = math.remainder(yaw - previous[2], math.tau) / dt_s
        q = quaternion_from_euler(0.0, pitch, yaw)
        v = self.vehicle
        known = v.fresh(now_ns) and finite(v.yaw_rad, v.yaw_rate_rads)
        delta_yaw, delta_yaw_rate = (v.yaw_rad, v.yaw_rate_rads) if known else (math.nan, math.nan)
        self.b.mav.gimbal_device_attitude_status_send(
            0, 0, self.b.boot_ms(), FLAG_YAW_IN_VEHICLE_FRAME, list(q), 0.0, rate_pitch, rate_yaw,
            self.failure_flags(status), delta_yaw, delta_yaw_rate, 0,
        )  # fmt: skip
