"""Adapter: the thruster as a MAVLink Gimbal Protocol v2 gimbal device. The only module that imports pymavlink.

Like ArduPilot's AP_Mount frontend, it decodes, validates (NaNs, modes, targets) and answers with an
honest MAV_RESULT; the control loop never waits for it. Its own thread receives and sends:
- HEARTBEAT at 1 Hz as MAV_TYPE_GIMBAL, system_status from the service state;
- MAV_CMD_REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION) → COMMAND_ACK + the message, limits from the workspace;
  MAV_CMD_DO_FLIGHTTERMINATION param1 > 0.5 → e-stop, param1 = 0 exactly → clear, any other value → DENIED;
  every other command → UNSUPPORTED; as COMMAND_LONG or COMMAND_INT alike;
- GIMBAL_DEVICE_SET_ATTITUDE (angle or rate mode, RETRACT/NEUTRAL) → the setpoint mailbox; an earth-frame
  yaw (YAW_IN_EARTH_FRAME, or YAW_LOCK without a frame flag, as ArduPilot sends it) is turned into a
  vehicle-frame yaw with the heading from AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, and refused while that is stale;
- GIMBAL_DEVICE_ATTITUDE_STATUS broadcast (target 0/0) at ``status_rate_hz`` from the FK estimate (none before
  the first one; every field finite), yaw in the vehicle frame, failure flags from the faults;
- the parameter protocol over ``tvc.control.params``; MAVLink 2 signing with a persisted timestamp;
- STATUSTEXT when the setpoint link is lost (neutral) and when it returns.
Over UDP each datagram is parsed on its own and output goes to a bounded set of live peers
(``tvc.io.mavlink_link``); answers to a request go to its sender. pymavlink's ``mavfile`` bookkeeping (per
source and per message id, unbounded) is not used: the device parses with the protocol object only.

Refused input of any kind is counted by reason and logged through ``EventLog.limited`` (the first at once,
then one record per reason every 10 s with the count and how many were suppressed).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections import Counter
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any, Protocol

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

import tvc
from tvc.config import Config
from tvc.control.params import ParamStore
from tvc.control.setpoint import MAX_RATE_RADS, Setpoint, SetpointMailbox, SetpointMode
from tvc.control.status import Fault, LimitedView, ServiceState, TickStatus
from tvc.errors import ConfigError
from tvc.faults import FaultAction, FaultKind
from tvc.io.log import LIMITED_INTERVAL_S, EventLog
from tvc.io.mavlink_link import Address, UdpLink
from tvc.io.worker import Worker
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.spatial import euler_from_quaternion, quaternion_from_euler
from tvc.mechanism.workspace import Workspace

GIMBAL_DEVICE_INFORMATION: int = mavlink2.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION
FLAG_RETRACT: int = mavlink2.GIMBAL_DEVICE_FLAGS_RETRACT
FLAG_NEUTRAL: int = mavlink2.GIMBAL_DEVICE_FLAGS_NEUTRAL
FLAG_YAW_LOCK: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_LOCK
FLAG_YAW_IN_VEHICLE_FRAME: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
FLAG_YAW_IN_EARTH_FRAME: int = mavlink2.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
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
VEHICLE_ATTITUDE_MAX_AGE_S = 0.5  # AUTOPILOT_STATE_FOR_GIMBAL_DEVICE comes at 50 Hz: older than this is stale
_EARTH_FRAME_TEXT_INTERVAL_S = 5.0
_MAX_WAIT_S = 0.1  # the longest the thread blocks on the link (how fast it sees a stop request)
_MAX_BATCH = 64  # datagrams handled before the periodic sends are looked at again
_AXIS_SHARE = 0.25  # AT_*_LIMIT: an axis cut by at least this share of the most-cut axis
_FAULT_FLAGS = {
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
    # ``mavlink.load_findings_block_arming`` says so, or their action holds or disables the thruster (``_load_flags``)
    FaultKind.DUCT_FOULING: FAIL_MOTOR,
    FaultKind.LEG_FRICTION: FAIL_MOTOR,
}
_FAULT_TEXT = {  # + the detail, within 50 chars: the faults about the thruster's condition, which a pilot should read
    FaultKind.DUCT_FOULING: "TVC duct fouled",
    FaultKind.LEG_FRICTION: "TVC friction",
    FaultKind.LEG_TRACKING: "TVC not following",
}


def load_fault_flags(cfg: Config) -> dict[FaultKind, int]:
    """The failure flags of the load monitor's findings: none (a STATUSTEXT and the records only: ArduPilot's mount
    stays healthy, arming is not refused) while their action is ``report``, MOTOR_ERROR (the mount "not healthy",
    arming refused) with ``mavlink.load_findings_block_arming`` or an action that holds or disables."""
    block = cfg.mavlink.load_findings_block_arming
    actions = cfg.control.fault_actions
    return {
        k: _FAULT_FLAGS[k] if block or actions.for_kind(k) != FaultAction.REPORT else 0
        for k in (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)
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
_UNIT_TOLERANCE = 1e-3
_MESSAGE_ID_END = 1 << 24  # MAVLink 2 message ids have 24 bits
_CONE_MARGIN_RAD = math.radians(1.0)  # a request is turned onto the cone this much beyond the reachable set


class _MAVLink(mavlink2.MAVLink):
    """pymavlink's protocol object, with the signature checked before a stream's timestamp is recorded.

    pymavlink records the timestamp first, so a frame with a wrong key that claims a real peer's stream and
    a future timestamp would make that peer's valid frames look like replays. Here a bad signature changes
    nothing.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        h = hashlib.new("sha256")
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return bool(super().check_signature(msgbuf, srcSystem, srcComponent))

    def parse_datagram(self, data: bytes) -> tuple[list[Any], int]:
        """The messages of one datagram, parsed from a clean state, and how many bytes were left over
        (a frame cut short); nothing carries over to the next datagram."""
        self.reset_parser()
        msgs = self.parse_buffer(data) or []
        leftover = self.buf_len()
        self.reset_parser()
        return msgs, leftover

    def reset_parser(self) -> None:
        self.buf = bytearray()
        self.buf_index = 0
        self.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.have_prefix_error = False


def mavlink2_connection(url: str, system_id: int, component_id: int) -> Any:
    """A pymavlink connection that speaks MAVLink 2 from the first byte, without touching os.environ.

    pymavlink's default dialect is MAVLink 1; its auto-switch on the first v2 frame sets MAVLINK20 for the
    whole process and replaces ``conn.mav`` (losing any signing setup). So the v2 protocol object is put in
    place here and the auto-switch is turned off.
    """
    conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
    conn.mav = _MAVLink(conn, srcSystem=system_id, srcComponent=component_id)
    conn.mav.robust_parsing = True  # bad bytes become BAD_DATA messages (counted), not exceptions
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    return conn


def _text_for(f: Fault) -> str:
    """A fault as a STATUSTEXT: its name and its detail, ASCII, within MAVLink's 50 characters."""
    return f"{_FAULT_TEXT[f.kind]}: {f.detail}".encode("ascii", "replace").decode()[:50]


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def mavlink_version(version: str) -> int:
    """A version string as GIMBAL_DEVICE_INFORMATION's firmware_version/hardware_version carry it:
    major in bits 0-7, minor 8-15, patch 16-23, dev 24-31 (``0.1.0`` → 0x00000100; ``1.2.3.dev4`` → 0x04030201)."""
    parts = [int("".join(c for c in p if c.isdigit()) or 0) for p in version.split(".")[:4]]
    parts += [0] * (4 - len(parts))
    return sum(min(v, 255) << (8 * i) for i, v in enumerate(parts))


def _wrap_pi(angle_rad: float) -> float:
    return math.remainder(angle_rad, math.tau)


class _Link(Protocol):
    counters: Counter[str]
    datagrams: bool

    def receive(self) -> tuple[bytes, Address | None] | None: ...
    def heard(self, addr: Address) -> None: ...
    def write(self, buf: bytes) -> None: ...
    def replying(self, addr: Address | None) -> AbstractContextManager[None]: ...
    def wait(self, timeout_s: float) -> None: ...
    def close(self) -> None: ...


class _DatagramLink(UdpLink):
    datagrams = True


class _StreamLink:
    """tcp or serial through pymavlink's ``mavfile`` (bytes only): a stream, so the parser keeps its state."""

    datagrams = False

    def __init__(self, url: str, system_id: int, component_id: int, parser: Callable[[], Any]) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
        self.counters: Counter[str] = Counter()
        self._parser = parser

    def receive(self) -> tuple[bytes, Address | None] | None:
        data = self.conn.recv(self._parser().bytes_needed())
        return (bytes(data, "latin-1") if isinstance(data, str) else bytes(data), None) if data else None

    def heard(self, addr: Address) -> None:
        pass

    def write(self, buf: bytes) -> None:
        self.conn.write(buf)

    def replying(self, addr: Address | None) -> AbstractContextManager[None]:
        return nullcontext()

    def wait(self, timeout_s: float) -> None:
        self.conn.select(timeout_s)

    def close(self) -> None:
        self.conn.close()


def _open_link(url: str, system_id: int, component_id: int, parser: Callable[[], Any]) -> _Link:
    if url.split(":", 1)[0] in ("udpin", "udp", "udpout"):
        return _DatagramLink(url)
    return _StreamLink(url, system_id, component_id, parser)


class GimbalDevice(Worker):
    thread_name = "mavlink"
    refusal_log_interval_s = LIMITED_INTERVAL_S  # one log record per refusal reason at most this often

    def __init__(
        self,
        cfg: Config,
        mailbox: SetpointMailbox,
        status: Callable[[], TickStatus | None],
        workspace: Workspace,
        params: ParamStore,
        on_estop: Callable[[], None],
        on_clear: Callable[[], None],
        log: EventLog,
        connection: str | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.mcfg = cfg.mavlink
        self.mailbox = mailbox
        self.status = status
        self.ws = workspace
        self.params = params
        self.on_estop = on_estop
        self.on_clear = on_clear
        self.log = log
        self.map = GimbalMap(self.mcfg.mount_rpy_deg, workspace.reach_rad() + _CONE_MARGIN_RAD)
        self._load_flags = load_fault_flags(cfg)
        self.url = connection or self.mcfg.connection
        self.counters: Counter[str] = Counter(internal_errors=0)  # internal_errors: a handler raised (always shown)
        self.started_ns = time.monotonic_ns()
        self.link = _open_link(self.url, self.mcfg.system_id, self.mcfg.component_id, lambda: self.mav)
        self.mav = _MAVLink(self.link, srcSystem=self.mcfg.system_id, srcComponent=self.mcfg.component_id)
        self.mav.robust_parsing = True  # bad bytes become BAD_DATA messages (counted), not exceptions
        self.state_dir = Path(self.mcfg.state_dir)
        self._signing_ts_file = self.state_dir / "signing_timestamp"
        if self.mcfg.signing_key_file:
            self._setup_signing()
        self._was_fresh = False
        self._ever_fresh = False
        self._texted_faults: frozenset[tuple[FaultKind, int | None]] = frozenset()
        self._attitude: tuple[int, float, float] | None = None  # (monotonic ns, pitch, yaw) of the last estimate
        self._vehicle_yaw_rad = math.nan  # heading from AUTOPILOT_STATE_FOR_GIMBAL_DEVICE
        self._vehicle_yaw_rate_rads = 0.0
        self._vehicle_ns: int | None = None
        self._earth_text_ns: int | None = None
        self._sender: Address | None = None  # the address of the datagram being handled

    # ------------------------------------------------------------------ setup
    def _setup_signing(self) -> None:
        path = self.mcfg.signing_key_file
        try:
            key = bytes.fromhex(Path(path).read_text().strip())
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError("mavlink.signing_key_file", f"cannot read {path}: {exc}") from None
        except ValueError:
            raise ConfigError("mavlink.signing_key_file", f"{path} must hold the 32-byte key as 64 hex digits") from None
        if len(key) != 32:
            raise ConfigError("mavlink.signing_key_file", f"{path}: a MAVLink signing key has 32 bytes, found {len(key)}")
        saved = 0
        if self._signing_ts_file.exists():
            try:
                saved = int(self._signing_ts_file.read_text().strip())
            except ValueError:
                saved = 0
        now_ts = int((time.time() - 1420070400) * 1e5)  # 10 µs units since 2015-01-01, the MAVLink epoch
        required = self.mcfg.signing_required

        def allow_unsigned(mav: Any, msg_id: int) -> bool:
            # asked for unsigned and for badly signed frames alike; the autopilot's heartbeats may be unsigned
            return not required or msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT

        signing = self.mav.signing  # as pymavlink's mavfile.setup_signing does it
        signing.secret_key = key
        signing.sign_outgoing = True
        signing.allow_unsigned_callback = allow_unsigned
        signing.link_id = 0
        signing.timestamp = max(saved + 1, now_ts)

    def _limits(self, tilt_max_rad: float) -> dict[str, float]:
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

    def _after_stop(self) -> None:
        self._persist_signing()
        self.link.close()

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        """Handle what came, do the periodic sends that are due, then block on the link until the next one.

        The thread wakes only for a datagram or a due send (at most ``_MAX_WAIT_S`` apart), not at a polling
        rate: it shares the interpreter with the control loop.
        """
        hb_period = 1.0 / self.mcfg.heartbeat_rate_hz
        next_hb = next_status = time.monotonic()
        next_persist = time.monotonic() + 10.0
        while not self._stop.is_set():
            got = False
            for _ in range(_MAX_BATCH):  # what has come, up to a batch; then the periodic sends get their turn
                if not self._receive_one():
                    break
                got = True
            now = time.monotonic()
            status = self.status()
            if now >= next_hb:
                next_hb = now + hb_period
                self._send(self._heartbeat, status)
            rate = self.params.get("TVC_ATT_HZ") or self.mcfg.status_rate_hz
            if now >= next_status and status:
                next_status = now + 1.0 / rate
                self._send(self._attitude_status, status)
            self._link_text(status)
            self._fault_text(status)
            if now >= next_persist:
                next_persist = now + 10.0
                self._persist_signing()
            if not got:
                due = min(next_hb, next_status if status else now + _MAX_WAIT_S)  # no status yet: nothing to report
                self.link.wait(min(max(due - now, 0.0), _MAX_WAIT_S))

    def _receive_one(self) -> bool:
        """Read one datagram (or one read of a stream) and handle its messages; False when nothing came."""
        try:
            got = self.link.receive()
        except OSError as exc:  # a broken link: counted, never fatal
            self.counters["receive_errors"] += 1
            self.log.limited("mavlink_receive_failed", "mavlink_receive_failed", error=str(exc))
            time.sleep(0.05)
            return False
        if got is None:
            return False
        data, self._sender = got
        self.counters["datagrams" if self.link.datagrams else "reads"] += 1
        try:
            if self.link.datagrams:
                msgs, leftover = self.mav.parse_datagram(data)
                if leftover:
                    self.counters["truncated_datagram"] += 1
            else:
                msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink's parser must never stop the endpoint either
            self.counters["internal_errors"] += 1
            self.log.limited("mavlink_parse_failed", "mavlink_parse_failed", level="error", error=repr(exc))
            return True
        for msg in msgs:
            try:
                self._handle(msg)
            except Exception as exc:  # a bug or an odd message must never stop the endpoint
                self.counters["internal_errors"] += 1
                self.log.limited(
                    f"mavlink_handler_failed:{msg.get_type()}",
                    "mavlink_handler_failed",
                    level="error",
                    message=msg.get_type(),
                    error=repr(exc),
                )
        self._sender = None
        return True

    def _send(self, fn: Callable[[TickStatus | None], None], status: TickStatus | None) -> None:
        try:
            fn(status)
        except OSError as exc:  # the link is down: try again next time
            self.counters["send_errors"] += 1
            self.log.limited("mavlink_send_failed", "mavlink_send_failed", error=str(exc))

    def _reply(self) -> AbstractContextManager[None]:
        """Sends within go to the sender of the message being handled only."""
        return self.link.replying(self._sender)

    def _persist_signing(self) -> None:
        signing = self.mav.signing
        if not signing.secret_key:
            return
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            tmp = self._signing_ts_file.with_suffix(".tmp")
            tmp.write_text(str(int(signing.timestamp)))
            os.replace(tmp, self._signing_ts_file)
        except OSError as exc:
            self.log.event("signing_timestamp_not_saved", level="warning", error=str(exc))

    def _boot_ms(self) -> int:
        return (time.monotonic_ns() - self.started_ns) // 1_000_000 & 0xFFFFFFFF

    # ------------------------------------------------------------------ outgoing
    def _heartbeat(self, status: TickStatus | None) -> None:
        state = ServiceState.WAITING if status is None else status.state
        if status is not None and state == ServiceState.ACTIVE:
            system_status = mavlink2.MAV_STATE_ACTIVE if status.setpoint_fresh else mavlink2.MAV_STATE_STANDBY
        else:
            system_status = _SYSTEM_STATUS.get(state, mavlink2.MAV_STATE_BOOT)
        self.mav.heartbeat_send(mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, system_status)

    def _attitude_status(self, status: TickStatus | None) -> None:
        """Broadcast (target 0/0) as the message definition says: ArduPilot's router hands the mount driver only
        what is addressed to 0 or to the autopilot. Yaw is relative to the vehicle (YAW_IN_VEHICLE_FRAME).

        The attitude of the newest FK estimate, or of the last one while there is none (the failure flags then
        say why); nothing before the first estimate. The angular velocities are the change of the attitude
        since the previous status; delta_yaw and its rate are the vehicle's heading and yaw rate from
        AUTOPILOT_STATE_FOR_GIMBAL_DEVICE while that is fresh, else 0. No field is ever NaN or infinite."""
        if status is None:
            return  # nothing measured yet: nothing to report
        est = status.estimate
        now_ns = time.monotonic_ns()
        previous = self._attitude
        if est is not None:
            pitch, yaw = self.map.attitude_for(math.radians(est.alpha_deg), math.radians(est.beta_deg))
            if _finite(pitch, yaw):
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
        fresh = self._vehicle_fresh(now_ns) and _finite(self._vehicle_yaw_rad, self._vehicle_yaw_rate_rads)
        delta_yaw, delta_yaw_rate = (self._vehicle_yaw_rad, self._vehicle_yaw_rate_rads) if fresh else (0.0, 0.0)
        failure = 0
        for f in status.faults:
            failure |= self._load_flags.get(f.kind, _FAULT_FLAGS.get(f.kind, FAIL_SOFTWARE))
        lim = status.limited
        if lim and lim.at_limit:
            failure |= self._limit_flags(lim)
        if status.state == ServiceState.ESTOP:
            failure |= FAIL_MOTOR
        self.mav.gimbal_device_attitude_status_send(
            0,
            0,
            self._boot_ms(),
            FLAG_YAW_IN_VEHICLE_FRAME,
            list(q),
            0.0,
            rate_pitch,
            rate_yaw,
            failure,
            delta_yaw,
            delta_yaw_rate,
            0,
        )

    def _limit_flags(self, lim: LimitedView) -> int:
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

    def _information(self) -> None:
        status = self.status()
        tilt_max_deg = self.cfg.limits.tilt_max_deg if status is None else status.tilt_max_deg
        lim = self._limits(math.radians(tilt_max_deg))
        version = mavlink_version(tvc.__version__)
        self.mav.gimbal_device_information_send(
            self._boot_ms(),
            b"tvc",
            b"3-RPS vectored thruster",
            b"",
            version,
            version,
            0,
            CAPS,
            0,
            0.0,
            0.0,
            lim["pitch_min"],
            lim["pitch_max"],
            lim["yaw_min"],
            lim["yaw_max"],
            0,
        )

    def _statustext(self, severity: int, text: str) -> None:
        self._send(lambda _: self.mav.statustext_send(severity, text.encode()[:50]), None)

    def _link_text(self, status: TickStatus | None) -> None:
        fresh = status is not None and status.setpoint_fresh
        if fresh == self._was_fresh:
            return
        self._was_fresh = fresh
        origin = status.setpoint.origin if status is not None and status.setpoint is not None else "?"
        if fresh:
            text = "TVC setpoints resumed" if self._ever_fresh else "TVC setpoints received"
            self._ever_fresh = True
        else:
            timeout_s = self.cfg.control.setpoint_timeout_s if status is None else status.setpoint_timeout_s
            text = f"TVC no setpoint for {timeout_s:g}s: {self.cfg.control.fault_actions.setpoint_timeout.value}"
        self.log.event("setpoint_link", fresh=fresh, origin=origin)
        self._statustext(mavlink2.MAV_SEVERITY_INFO if fresh else mavlink2.MAV_SEVERITY_WARNING, text)

    def _fault_text(self, status: TickStatus | None) -> None:
        """A STATUSTEXT (warning) for each fault of ``_FAULT_TEXT`` as it is raised; one that clears is not texted."""
        if status is None:
            return
        found = [f for f in status.faults if f.kind in _FAULT_TEXT]
        active = frozenset((f.kind, f.leg) for f in found)
        for f in found:
            if (f.kind, f.leg) not in self._texted_faults:
                self.log.event("fault_text", kind=f.kind.value, leg=f.leg, detail=f.detail)
                self._statustext(mavlink2.MAV_SEVERITY_WARNING, _text_for(f))
        self._texted_faults = active

    # ------------------------------------------------------------------ incoming
    def _for_me(self, msg: Any) -> bool:
        """Addressed to this system and component (or broadcast)? Others are ignored and counted."""
        mine = msg.target_system in (0, self.mcfg.system_id) and msg.target_component in (0, self.mcfg.component_id)
        if not mine:
            self._refused("not_for_me", system=msg.target_system, component=msg.target_component)
        return mine

    def _refused(self, reason: str, event: str = "mavlink_input_refused", level: str = "warning", **fields: Any) -> None:
        """Count refused input under ``reason`` and log it rate-limited per reason (``EventLog.limited``)."""
        self.counters[reason] += 1
        self.log.limited(f"mavlink_{reason}", event, level=level, interval_s=self.refusal_log_interval_s, **fields)

    def _refuse_setpoint(self, reason: str) -> None:
        """A setpoint refused before the mailbox: counted there (``rejected.setpoints``), logged rate-limited."""
        self.mailbox.reject(reason)
        self.log.limited(reason, "mavlink_setpoint_refused", interval_s=self.refusal_log_interval_s)

    def _put_setpoint(self, sp: Setpoint) -> None:
        if not self.mailbox.put(sp):  # the mailbox's own validation refused it (and counted it)
            self.log.limited(
                f"{sp.origin}_invalid", "mavlink_setpoint_refused", interval_s=self.refusal_log_interval_s, mode=sp.mode.value
            )

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._refused("bad_signature" if "signature" in str(getattr(msg, "reason", "")) else "bad_data")
            return
        if kind.startswith("UNKNOWN_"):
            self._refused("unknown_message")
            return
        if self._sender is not None and (msg.get_signed() or not self.mcfg.signing_required):
            self.link.heard(self._sender)  # a valid message: its sender is a peer (bounded, expires when silent)
        handler = {
            "COMMAND_LONG": self._command,
            "COMMAND_INT": self._command,
            "GIMBAL_DEVICE_SET_ATTITUDE": self._set_attitude,
            "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE": self._vehicle_state,
            "PARAM_REQUEST_LIST": self._param_list,
            "PARAM_REQUEST_READ": self._param_read,
            "PARAM_SET": self._param_set,
        }.get(kind)
        if handler is None:
            return
        if self.mcfg.signing_required and not msg.get_signed():  # pymavlink drops them already; defence in depth
            self._refused("rejected_unsigned", message=kind)
            return
        handler(msg)

    def _ack(self, msg: Any, result: int) -> None:
        with self._reply():
            self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, msg: Any) -> None:
        """COMMAND_LONG and COMMAND_INT alike: the same commands, params and ACKs (param1 is a float in both)."""
        if not self._for_me(msg):
            return
        p1 = float(msg.param1)
        if msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            # param1 is a message id: a whole number of 24 bits, else the request is invalid (DENIED)
            if not (_finite(p1) and p1 == math.floor(p1) and 0 <= p1 < _MESSAGE_ID_END):
                self._refused("request_message_invalid", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_DENIED)
            elif int(p1) == GIMBAL_DEVICE_INFORMATION:
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
                with self._reply():
                    self._information()
            else:
                self._refused("request_message_unsupported", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)
        elif msg.command == mavlink2.MAV_CMD_DO_FLIGHTTERMINATION:
            # MAVLink: "Flight termination activated if > 0.5"; only an exact 0 clears; anything else is ambiguous
            if _finite(p1) and p1 > 0.5:
                self.on_estop()
                self.log.event("estop_requested", origin="mavlink", system=msg.get_srcSystem())
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
            elif p1 == 0.0:
                self.on_clear()
                self.log.event("clear_requested", origin="mavlink", system=msg.get_srcSystem())
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
            else:
                self._refused("flight_termination_ambiguous", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_DENIED)
        else:
            self._refused("unsupported_command", command=msg.command)
            self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)

    def _vehicle_state(self, msg: Any) -> None:
        """AUTOPILOT_STATE_FOR_GIMBAL_DEVICE from the vehicle's own system: its heading, for earth-frame yaw."""
        if not self._for_me(msg):
            return
        if msg.get_srcSystem() != self.mcfg.system_id:
            self.counters["vehicle_state_other_system"] += 1
            return
        q = tuple(float(v) for v in msg.q)
        norm = math.sqrt(sum(v * v for v in q)) if _finite(*q) else math.nan
        if not abs(norm - 1.0) <= _UNIT_TOLERANCE:
            self.counters["vehicle_state_invalid"] += 1
            return
        self._vehicle_yaw_rad = euler_from_quaternion(tuple(v / norm for v in q))[2]  # type: ignore[arg-type]
        rate = float(msg.angular_velocity_z)
        self._vehicle_yaw_rate_rads = rate if _finite(rate) else 0.0
        self._vehicle_ns = time.monotonic_ns()
        self.counters["vehicle_state"] += 1

    def _vehicle_fresh(self, now_ns: int) -> bool:
        return self._vehicle_ns is not None and now_ns - self._vehicle_ns <= VEHICLE_ATTITUDE_MAX_AGE_S * 1e9

    def _refuse_earth_frame(self, now_ns: int) -> None:
        """Counted in the mailbox; a STATUSTEXT names why (the first time, then at most every few seconds)."""
        self._refuse_setpoint("mavlink_earth_frame_no_vehicle_attitude")
        if self._earth_text_ns is None or now_ns - self._earth_text_ns >= _EARTH_FRAME_TEXT_INTERVAL_S * 1e9:
            self._earth_text_ns = now_ns
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "TVC earth-frame yaw refused: no vehicle attitude")

    def _set_attitude(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        now = time.monotonic_ns()
        flags = int(msg.flags)
        if flags & (FLAG_RETRACT | FLAG_NEUTRAL):
            self._put_setpoint(Setpoint(SetpointMode.NEUTRAL, now, "mavlink"))
            return
        # yaw relative to North: YAW_IN_EARTH_FRAME, or (as ArduPilot marks it) YAW_LOCK without a frame flag
        earth = bool(flags & FLAG_YAW_IN_EARTH_FRAME) or (
            bool(flags & FLAG_YAW_LOCK) and not flags & (FLAG_YAW_IN_VEHICLE_FRAME | FLAG_YAW_IN_EARTH_FRAME)
        )
        if earth and not self._vehicle_fresh(now):
            self._refuse_earth_frame(now)
            return
        q = tuple(float(v) for v in msg.q)
        rates = (float(msg.angular_velocity_x), float(msg.angular_velocity_y), float(msg.angular_velocity_z))
        if _finite(*q):
            norm = math.sqrt(sum(v * v for v in q))
            if abs(norm - 1.0) > _UNIT_TOLERANCE:
                self._refuse_setpoint("mavlink_not_unit_quaternion")
                return
            _, pitch, yaw = euler_from_quaternion(tuple(v / norm for v in q))  # type: ignore[arg-type]
            if earth:
                yaw = _wrap_pi(yaw - self._vehicle_yaw_rad)
            # any direction: beyond the reachable set it is turned back on its own azimuth (the loop's clamp
            # then takes it to the boundary); only a force asked straight backwards has no direction to turn to
            tilt = self.map.tilt_for(pitch, yaw)
            if tilt is None:
                self._refuse_setpoint("mavlink_no_thrust_direction")
                return
            self._put_setpoint(Setpoint(SetpointMode.ANGLE, now, "mavlink", tilt[0], tilt[1]))
        elif all(math.isnan(v) for v in q) and _finite(rates[1], rates[2]):
            yaw_rate = rates[2] - self._vehicle_yaw_rate_rads if earth else rates[2]
            if max(abs(rates[1]), abs(yaw_rate)) > MAX_RATE_RADS:
                self._refuse_setpoint("mavlink_rate_out_of_range")
                return
            status = self.status()
            lim = None if status is None else status.limited
            a0, b0 = (0.0, 0.0) if lim is None else (math.radians(lim.alpha_deg), math.radians(lim.beta_deg))
            step = self.map.rates_for(a0, b0, rates[1], yaw_rate)
            if step is None:
                self._refuse_setpoint("mavlink_no_thrust_direction")
                return
            self._put_setpoint(Setpoint(SetpointMode.RATE, now, "mavlink", alpha_rate_rads=step[0], beta_rate_rads=step[1]))
        else:
            self._refuse_setpoint("mavlink_no_valid_attitude")

    def _param_value(self, name: str, index: int) -> None:
        value = self.params.get(name)
        self.mav.param_value_send(
            name.encode(),
            float(value if value is not None else math.nan),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(self.params.names()),
            index,
        )

    def _param_list(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        with self._reply():
            for i, name in enumerate(self.params.names()):
                self._param_value(name, i)

    def _param_read(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        names = self.params.names()
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        if msg.param_index >= 0 and msg.param_index < len(names):
            name = names[msg.param_index]
        if name in names:
            with self._reply():
                self._param_value(name, names.index(name))
        else:
            self._refused("param_unknown", name=name[:16], index=msg.param_index)

    def _param_set(self, msg: Any) -> None:
        """Answered with a PARAM_VALUE to every peer (the parameter protocol broadcasts a change)."""
        if not self._for_me(msg):
            return
        names = self.params.names()
        name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")).rstrip("\x00")
        if name not in names:
            self._refused("param_unknown", name=name[:16])
            return
        ok, reason = self.params.set(name, float(msg.param_value))
        if not ok:
            self._refused("param_refused", event="param_refused", name=name, value=float(msg.param_value), why=reason)
        else:
            self.log.event("param_set", name=name, value=float(msg.param_value))
        self._param_value(name, names.index(name))

    def peers(self) -> list[Address]:
        """Where the periodic output goes now (configured peers, then the live ones)."""
        return self.link.targets() if isinstance(self.link, UdpLink) else []

    def snapshot_counters(self) -> dict[str, int]:
        out = dict(self.counters)
        out.update(self.link.counters)
        if isinstance(self.link, UdpLink):
            out["peers"] = len(self.link.peers)
        signing = self.mav.signing
        if signing.secret_key:
            out["signing_rejected"] = int(signing.reject_count)
            out["signed_ok"] = int(signing.goodsig_count)
        return out
