"""What the driver knows of CiA 402 drives, pure: the same feedback and heartbeat records as ``BusState``, from
TPDOs, heartbeats and EMCY frames, and the frames of a tick (one RPDO per drive, then the SYNC).

The core's actions become goals the drives are walked to, one controlword a tick: ENABLE → shutdown 0x06,
switch on 0x07, enable operation 0x0F; DISABLE → disable voltage 0x00; ESTOP → quick stop 0x02 (in the same
tick's RPDO, applied at its SYNC); CLEAR_FAULT → fault reset 0x80 from a fault (then disable voltage), disable
voltage from quick stop active. The power states map onto the firmware states the core knows (``FIRMWARE_OF``);
EMCY error codes onto its error flags (``emcy_flags``). A drive whose TPDO is missing ``tpdo_missing_syncs``
SYNCs in a row is silent (a fault handed to the core, ``findings``). Gains are the configured ones (a CiA 402
drive has no KP/KI/KD).

A drive that sends a boot-up after it was operational has reset (its configuration is gone): it is re-booted here,
alone, while the loop goes on ticking: the identity read and checked and the boot's configuration written
(``tvc.protocol.cia402_objects``, one expedited SDO a tick, each answer within ``sdo_timeout_s``, a request sent
again ``boot_retries`` times), then NMT start and its heartbeat or a TPDO reporting operational within
``boot_timeout_s``. Meanwhile it is ``silent`` (as the DBC firmware's reboot: hold); then it is IDLE, and the core's
recovery enables it again. A refusal, a wrong identity or the retries spent is an ``actuator_fault`` naming the node
and the object, which stays until the drive boots again or the service restarts. Each step is a ``RebootNote``.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass

from tvc.config import Config
from tvc.control.feedforward import ActuatorGains
from tvc.control.status import Fault
from tvc.control.supervisor import LegFeedback, LegHeartbeat, Legs
from tvc.control.tick import TickOutput
from tvc.faults import FaultKind
from tvc.protocol import cia402 as co
from tvc.protocol import cia402_objects as objects
from tvc.protocol.codec import GROUP_NODE, Action, ErrorFlag, FeedbackFlag, FirmwareState

FIRMWARE_OF = {
    co.State.NOT_READY: FirmwareState.BOOT,
    co.State.SWITCH_ON_DISABLED: FirmwareState.IDLE,
    co.State.READY: FirmwareState.IDLE,
    co.State.SWITCHED_ON: FirmwareState.IDLE,
    co.State.OPERATION_ENABLED: FirmwareState.ENABLED,
    co.State.QUICK_STOP_ACTIVE: FirmwareState.ESTOP,
    co.State.FAULT_REACTION: FirmwareState.FAULT,
    co.State.FAULT: FirmwareState.FAULT,
}


def emcy_flags(code: int) -> ErrorFlag:
    """The driver's error flags for an EMCY error code (``ErrorFlag(0)``: only the statusword's fault acts)."""
    if code in (0x8611, 0x7121):  # following error, motor blocked: the leg does not follow
        return ErrorFlag.JAM
    if code >> 8 == 0x73:  # sensor
        return ErrorFlag.SENSOR_FAULT
    if code == 0x8130:  # the drive lost the master's heartbeat or SYNC
        return ErrorFlag.WATCHDOG
    if code >> 12 == 0x2:  # current
        return ErrorFlag.FORCE_LIMIT
    if code >> 8 in (0x81, 0x82):  # communication, protocol
        return ErrorFlag.BAD_FRAME
    return ErrorFlag(0)


@dataclass(frozen=True)
class EmcyNote:
    """An EMCY frame a drive sent, decoded (for the log)."""

    leg: int
    emcy: co.Emcy


@dataclass(frozen=True)
class RebootNote:
    """A step of a drive's re-boot at run time (for the log): "started", "done" or "failed" (``detail``: why)."""

    leg: int
    node: int
    outcome: str
    elapsed_s: float
    detail: str = ""


_NO_ERRORS = ErrorFlag(0)


@dataclass
class _Reboot:
    """A drive that reset at run time, being configured again: ``plan`` one SDO at a time, then NMT start."""

    started_ns: int
    plan: tuple[objects.SdoObject, ...]
    k: int = 0  # the next object of the plan (``len(plan)``: NMT start)
    sent_ns: int | None = None  # the request (or NMT start) in flight since
    tries: int = 0  # sends of the request in flight
    boot_ups: int = 1  # the boot-ups seen since it started (a drive that keeps resetting)
    failed: str | None = None  # why it stopped, with the object: the fault stays

    def started(self) -> bool:
        """Configured and NMT start sent, not failed: the drive's next sign of operational ends the re-boot."""
        return self.failed is None and self.k == len(self.plan) and self.sent_ns is not None


@dataclass
class _Drive:
    node: int
    scale: co.Scale
    goal: str = "disabled"
    fault_reset: bool = False
    statusword: int | None = None
    state: co.State | None = None
    position: int | None = None
    target: int | None = None  # the last target position sent, while the drive is enabled
    nmt: co.NmtState | None = None
    operational_seen: bool = False
    reboot: _Reboot | None = None
    errors: ErrorFlag = _NO_ERRORS  # from EMCY, latched until an EMCY 0x0000 or a fault reset
    heartbeat_ns: int | None = None
    syncs_unanswered: int = 0
    pp_target: int | None = None  # PP: the set-point in flight (bit 4 set, waiting for bit 12)
    pp_waiting: bool = False
    last_length_mm: float | None = None
    last_frame_ns: int = 0
    velocity_mms: float = 0.0


class Cia402Bus:
    def __init__(self, cfg: Config) -> None:
        c = cfg.actuators.cia402
        self._cfg = cfg
        self.cfg = c
        self.node_ids = node_ids = cfg.can.node_ids
        self.leg_of = {n: i for i, n in enumerate(node_ids)}
        self.csp = c.mode == "csp"
        self.drives = [
            _Drive(n, co.Scale(c.increments_per_mm[i], c.offset_mm[i], c.direction[i], c.rated_force_n[i]))
            for i, n in enumerate(node_ids)
        ]
        self.feedback: list[LegFeedback | None] = [None, None, None]
        self.heartbeat: list[LegHeartbeat | None] = [None, None, None]
        self._hb_key: list[tuple[object, ...] | None] = [None, None, None]
        configured = ActuatorGains.configured(cfg.actuator)
        self._gains: Legs[ActuatorGains] = (configured, configured, configured)
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.error_frames = 0
        self.counter = 0
        self.syncs_sent = 0
        self._notes: list[EmcyNote | RebootNote] = []

    def ingest(
        self,
        arbitration_id: int,
        data: bytes,
        stamp_ns: int,
        is_extended_id: bool = False,
        is_error_frame: bool = False,
        is_remote_frame: bool = False,
        frame_time_s: float | None = None,
    ) -> None:
        self.received += 1
        if is_error_frame:
            self.error_frames += 1
            return
        if is_remote_frame:
            self.rejected["remote_frame"] += 1
            return
        function, node = arbitration_id & 0x780, arbitration_id & 0x7F
        leg = self.leg_of.get(node)
        if is_extended_id or leg is None:
            self.rejected["foreign"] += 1
            return
        d = self.drives[leg]
        try:
            if function == co.TPDO1_BASE:
                self._tpdo(leg, d, co.decode_tpdo1(data), stamp_ns, frame_time_s)
            elif function == co.HEARTBEAT_BASE:
                self._heartbeat(leg, d, data, stamp_ns)
            elif function == co.SDO_TX_BASE:
                self._sdo_answer(leg, d, objects.decode_sdo_answer(data), stamp_ns)
            elif function == co.EMCY_BASE:
                self._emcy(leg, d, co.decode_emcy(node, data))
            elif function in (co.RPDO1_BASE, co.SDO_RX_BASE):
                self.rejected["unexpected_command"] += 1  # another master on the bus, or an echo
            else:
                self.rejected["unknown_id"] += 1
        except (ValueError, struct.error):
            self.rejected["bad_length"] += 1

    def _tpdo(self, leg: int, d: _Drive, pdo: co.Tpdo1, stamp_ns: int, frame_time_s: float | None) -> None:
        state = co.state_of(pdo.statusword)
        if state is None:
            self.rejected["bad_value"] += 1
            return
        d.statusword, d.state, d.position, d.syncs_unanswered = pdo.statusword, state, pdo.position, 0
        if d.reboot is not None and d.reboot.started():
            self._reboot_done(leg, d, stamp_ns)  # a TPDO: operational
        length = d.scale.length_mm(pdo.position)
        frame_ns = int(frame_time_s * 1e9) if frame_time_s else stamp_ns
        if d.last_length_mm is not None and frame_ns > d.last_frame_ns:
            d.velocity_mms = (length - d.last_length_mm) * 1e9 / (frame_ns - d.last_frame_ns)
        d.last_length_mm, d.last_frame_ns = length, frame_ns
        flags = 0
        if d.errors or state in (co.State.FAULT, co.State.FAULT_REACTION) or pdo.statusword & co.Sw.WARNING:
            flags |= FeedbackFlag.ERROR
        if pdo.statusword & co.Sw.INTERNAL_LIMIT:
            flags |= FeedbackFlag.AT_LIMIT
        force = d.scale.force_n(pdo.torque_per_mille) if pdo.torque_per_mille is not None and d.scale.rated_force_n else 0.0
        self.feedback[leg] = LegFeedback(
            d.node,
            length,
            d.velocity_mms,
            force,
            FIRMWARE_OF[state],
            FeedbackFlag(flags),
            self.syncs_sent & 0xF,
            stamp_ns=stamp_ns,
            frame_ns=frame_ns,
        )

    def _heartbeat(self, leg: int, d: _Drive, data: bytes, stamp_ns: int) -> None:
        if len(data) != 1:
            raise ValueError("heartbeat of other than 1 byte")
        try:
            state = co.NmtState(data[0] & 0x7F)
        except ValueError:
            self.rejected["bad_value"] += 1
            return
        d.nmt, d.heartbeat_ns = state, stamp_ns
        if state == co.NmtState.BOOT_UP and d.operational_seen:
            self._reboot_start(leg, d, stamp_ns)  # reset (power, watchdog): its PDO mapping and limits are gone
        elif state == co.NmtState.OPERATIONAL:
            d.operational_seen = True
            if d.reboot is not None and d.reboot.started():
                self._reboot_done(leg, d, stamp_ns)

    # ------------------------------------------------------------------ a drive's re-boot at run time
    def _reboot_start(self, leg: int, d: _Drive, now_ns: int) -> None:
        """Forget what the drive was (its power state, target, errors: a fresh drive, switch on disabled, that only
        the core's ENABLE walks again) and start configuring it; a drive that keeps resetting fails it."""
        previous = d.reboot
        r = d.reboot = _Reboot(now_ns, objects.IDENTITY + objects.configuration(self._cfg, leg, d.node))
        d.goal, d.fault_reset, d.statusword, d.state, d.target = "disabled", False, None, None, None
        d.pp_target, d.pp_waiting, d.errors, d.syncs_unanswered = None, False, _NO_ERRORS, 0
        if previous is not None and previous.failed is None:
            r.started_ns, r.boot_ups = previous.started_ns, previous.boot_ups + 1
            if r.boot_ups > self.cfg.boot_retries + 1:
                self._reboot_failed(leg, d, "boot-up", f"reset again {r.boot_ups - 1} times while it was re-booted", now_ns)
                return
        self._notes.append(RebootNote(leg, d.node, "started", 0.0, f"boot-up {r.boot_ups}"))

    def _sdo_answer(self, leg: int, d: _Drive, a: objects.SdoAnswer, now_ns: int) -> None:
        r = d.reboot
        if r is None or r.failed is not None or r.sent_ns is None or r.k >= len(r.plan):
            self.rejected["unexpected_sdo"] += 1
            return
        obj = r.plan[r.k]
        if (a.index, a.sub) != (obj.index, obj.sub):
            self.rejected["unexpected_sdo"] += 1
            return
        if a.kind == "abort":
            verb = "read" if obj.value is None else f"write of {obj.value}"
            self._reboot_failed(leg, d, obj.name, f"{verb} refused, SDO abort 0x{a.abort_code:08X} ({a.abort_text})", now_ns)
            return
        if (a.kind == "upload") != (obj.value is None):
            self._reboot_failed(leg, d, obj.name, f"answered with a {a.kind} (a segmented transfer is not supported)", now_ns)
            return
        if obj.value is None and (refusal := objects.check(self._cfg, obj, a.value)) is not None:
            self._reboot_failed(leg, d, obj.name, refusal, now_ns)
            return
        r.k, r.sent_ns, r.tries = r.k + 1, None, 0

    def _reboot_done(self, leg: int, d: _Drive, now_ns: int) -> None:
        r = d.reboot
        assert r is not None
        d.reboot = None
        self._notes.append(RebootNote(leg, d.node, "done", (now_ns - r.started_ns) / 1e9, f"{len(r.plan)} SDO exchanges"))

    def _reboot_failed(self, leg: int, d: _Drive, what: str, detail: str, now_ns: int | None = None) -> None:
        r = d.reboot
        assert r is not None
        r.failed = f"node {d.node}, {what}: {detail}"
        elapsed = 0.0 if now_ns is None else (now_ns - r.started_ns) / 1e9
        self._notes.append(RebootNote(leg, d.node, "failed", elapsed, r.failed))

    def _reboot_frames(self, leg: int, d: _Drive, now_ns: int) -> list[tuple[int, bytes]]:
        """This tick's frame of a re-boot: the next SDO request, or the one in flight again once its answer is
        ``sdo_timeout_s`` late (``boot_retries`` times), or NMT start (again after ``boot_timeout_s``)."""
        r = d.reboot
        if r is None or r.failed is not None:
            return []
        c = self.cfg
        starting = r.k == len(r.plan)
        timeout_s = c.boot_timeout_s if starting else c.sdo_timeout_s
        if r.sent_ns is not None and now_ns - r.sent_ns < timeout_s * 1e9:
            return []
        if r.sent_ns is not None and r.tries > c.boot_retries:
            what = "NMT start" if starting else r.plan[r.k].name
            detail = (
                f"no heartbeat reporting operational within {c.boot_timeout_s:g} s"
                if starting
                else f"no SDO answer within {c.sdo_timeout_s:g} s"
            )
            self._reboot_failed(leg, d, what, f"{detail}, {r.tries} attempts", now_ns)
            return []
        r.sent_ns, r.tries = now_ns, r.tries + 1
        return [co.nmt(co.Nmt.START, d.node)] if starting else [objects.sdo_request(d.node, r.plan[r.k])]

    def _emcy(self, leg: int, d: _Drive, e: co.Emcy) -> None:
        d.errors = ErrorFlag(0) if e.code == 0 else d.errors | emcy_flags(e.code)
        self._notes.append(EmcyNote(leg, e))
        del self._notes[:-32]

    def snapshot(self) -> tuple[Legs[LegFeedback], Legs[LegHeartbeat]]:
        for leg, d in enumerate(self.drives):
            if d.heartbeat_ns is None:
                continue
            state = FIRMWARE_OF[d.state] if d.state is not None and d.nmt == co.NmtState.OPERATIONAL else FirmwareState.BOOT
            errors = d.errors
            if d.statusword is not None and d.statusword & co.Sw.FOLLOWING_ERROR:
                errors |= ErrorFlag.JAM
            key = (d.heartbeat_ns, state, errors)
            if key != self._hb_key[leg]:
                self._hb_key[leg] = key
                self.heartbeat[leg] = LegHeartbeat(d.node, state, errors, 0, 0, stamp_ns=d.heartbeat_ns)
        (f1, f2, f3), (h1, h2, h3) = self.feedback, self.heartbeat
        return (f1, f2, f3), (h1, h2, h3)

    def gains(self) -> Legs[ActuatorGains]:
        return self._gains

    def findings(self) -> tuple[Fault, ...]:
        """Faults the protocol shows that the records do not: TPDOs missing for SYNCs, a drive that reset."""
        out = []
        n = self.cfg.tpdo_missing_syncs
        for leg, d in enumerate(self.drives):
            if d.position is not None and d.syncs_unanswered >= n and d.reboot is None:  # re-booting: said below
                out.append(Fault(FaultKind.SILENT, leg, f"node {d.node}: no TPDO for {d.syncs_unanswered} SYNCs"))
            r = d.reboot
            if r is not None and r.failed is not None:
                out.append(Fault(FaultKind.ACTUATOR_FAULT, leg, f"re-boot after a reset failed: {r.failed}"))
            elif r is not None:
                out.append(Fault(FaultKind.SILENT, leg, f"node {d.node} reset (boot-up seen): re-booting it"))
        return tuple(out)

    def take_notes(self) -> tuple[EmcyNote | RebootNote, ...]:
        notes, self._notes = tuple(self._notes), []
        return notes

    def _act(self, d: _Drive, action: Action) -> None:
        if action == Action.ENABLE:
            d.goal = "enabled"
        elif action == Action.DISABLE:
            d.goal = "disabled"
        elif action == Action.ESTOP:
            d.goal = "quick_stop"
        elif action == Action.CLEAR_FAULT:
            d.goal = "disabled"
            d.fault_reset = d.state in (co.State.FAULT, co.State.FAULT_REACTION)
            if d.fault_reset:
                d.errors = ErrorFlag(0)
        else:
            self.rejected["action_not_mapped"] += 1  # REBOOT, HOME, SET_WATCHDOG: no CiA 402 equivalent here

    def frames_for(self, out: TickOutput, now_ns: int = 0) -> list[tuple[int, bytes]]:
        """One RPDO per drive (controlword and target), then the SYNC that applies them; before them, a drive's
        re-boot's SDO request or NMT start."""
        for node, action in out.controls:
            for d in self.drives if node == GROUP_NODE else [self.drives[self.leg_of[node]]] if node in self.leg_of else []:
                self._act(d, action)
        targets = out.group_target_mm
        frames = []
        for leg, d in enumerate(self.drives):
            if d.reboot is not None:
                frames += self._reboot_frames(leg, d, now_ns)
        for leg, d in enumerate(self.drives):
            if d.position is not None:
                d.syncs_unanswered += 1
            if d.fault_reset:
                d.fault_reset = False
                frames.append(co.rpdo1(d.node, co.Cw.FAULT_RESET, d.position or 0))
                continue
            cw = co.next_controlword(d.state, d.goal)
            enabled = d.state == co.State.OPERATION_ENABLED and cw == co.Cw.ENABLE_OPERATION
            if not enabled:
                d.target = d.pp_target = None
                d.pp_waiting = False
            elif targets is not None:
                d.target = d.scale.position(targets[leg])
            target = d.target if d.target is not None else d.position or 0
            if enabled and not self.csp:
                cw, target = self._pp(d, cw, target)
            frames.append(co.rpdo1(d.node, cw, target))
        frames.append(co.sync())
        self.syncs_sent += 1
        return frames

    def _pp(self, d: _Drive, cw: int, target: int) -> tuple[int, int]:
        """Profile position's handshake: a new set-point with bit 4 (and 5, change at once), held until the drive
        acknowledges it (statusword bit 12), then bit 4 cleared; the next new set-point once bit 12 is clear."""
        ack = d.statusword is not None and bool(d.statusword & co.Sw.SET_POINT_ACK)
        if d.pp_waiting:
            if ack:
                d.pp_waiting = False
                return cw | co.CW_CHANGE_IMMEDIATELY, d.pp_target if d.pp_target is not None else target
            return cw | co.CW_NEW_SET_POINT | co.CW_CHANGE_IMMEDIATELY, d.pp_target if d.pp_target is not None else target
        if not ack and target != d.pp_target:
            d.pp_target, d.pp_waiting = target, True
            return cw | co.CW_NEW_SET_POINT | co.CW_CHANGE_IMMEDIATELY, target
        return cw | co.CW_CHANGE_IMMEDIATELY, d.pp_target if d.pp_target is not None else target
