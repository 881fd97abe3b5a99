"""Three simulated CiA 402 drives on the same plant as the DBC firmware. Pure: frames in, frames out, time as an
argument.

Each drive is a ``canopen.LocalNode`` serving the object dictionary of the shipped EDS (config/tvc_drive.eds)
over SDO, with its own NMT (boot-up after ``sim.boot_time_s``, reset communication, start), heartbeat producer
(0x1017), the CiA 402 power state machine driven by the controlword, CSP (the target taken at each SYNC) and PP
(the set-point handshake, a profile at 0x6081), 0x607D software limits, a following-error check (0x6065/0x6066)
and EMCY on faults. The PDOs are packed and unpacked from the mapping the master wrote into 0x1600/0x1A00 and
sent only with a valid COB-ID (0x1400/0x1800 sub 1, bit 31 clear) and in NMT operational.

The motor behind each drive is the DBC simulator's ``ActuatorFirmware`` (its PID, sensor, brake and injected
faults) on the shared ``Plant``: the same legs, loads and friction. canopen's own heartbeat and PDO timers are
threads, so the NMT, heartbeat and PDOs are this module's, on the simulator's clock; LocalNode serves the SDOs
(an SDO request is answered at once, which lets the boot run in virtual time).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import can
import canopen
from canopen import SdoAbortedError
from canopen.objectdictionary import ODVariable

from firmware_sim.firmware import ActuatorFirmware
from firmware_sim.sim import Frame, Simulator
from tvc.config import Config, data_path
from tvc.protocol import cia402 as co
from tvc.protocol.codec import Action, Command, ErrorFlag, FaultMode, FirmwareState, ParamId
from tvc.units import NS_PER_S

_RESET_DELAY_NS = 20_000_000  # reset communication → boot-up
_TARGET_REACHED_MM = 0.2
_FORMATS = {8: "<B", 16: "<H", 32: "<I"}
_SIGNED = {8: "<b", 16: "<h", 32: "<i"}


class _Outbox(can.BusABC):
    """The LocalNode's bus: what it sends (SDO answers) is kept for the simulator to hand on."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        super().__init__(channel="cia402-sim")
        self._is_shutdown = True  # nothing to shut down: no socket, no thread

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def eds_path(name: str) -> str:
    return name if name.startswith("/") else str(data_path(name))


@dataclass
class DriveFaults:
    """What a test makes a drive do besides the motor's faults."""

    refuse: dict[tuple[int, int], int] = field(default_factory=dict)  # (index, sub) → SDO abort code on write
    following_error: bool = False  # the drive declares a following error (0x8611) at its next check


class Cia402Drive:
    def __init__(self, cfg: Config, fw: ActuatorFirmware, eds: str, now_ns: int) -> None:
        self.cfg = cfg
        self.fw = fw
        self.node = fw.node
        c = cfg.actuators.cia402
        self.scale = co.Scale(c.increments_per_mm[fw.leg], c.offset_mm[fw.leg], c.direction[fw.leg], 0.0)
        self.outbox = _Outbox()
        self.network = canopen.Network(self.outbox)
        self.local = canopen.LocalNode(self.node, canopen.import_od(eds, self.node))
        self.local._write_callbacks.remove(self.local.nmt.on_write)  # its heartbeat timer is a thread: ours is here
        self.local.add_write_callback(self._on_write)
        self.network.add_node(self.local)
        self.faults = DriveFaults()
        self._power_on(now_ns, float(cfg.sim.boot_time_s))

    # ------------------------------------------------------------------ lifecycle
    def _power_on(self, now_ns: int, delay_s: float) -> None:
        self.local.data_store.clear()
        self._values: dict[tuple[int, int], int] = {}
        self.nmt: co.NmtState | None = None  # None: booting, deaf
        self.boot_at_ns: int | None = now_ns + int(delay_s * NS_PER_S)
        self.state = co.State.NOT_READY
        self.controlword = 0
        self.pending_rpdo: bytes | None = None
        self.tpdo_due = False
        self.next_heartbeat_ns: int | None = None
        self.error_code = 0
        self.behind_since_ns: int | None = None
        self.target_mm: float | None = None
        self.pp_target_mm: float | None = None
        self.pp_ack = False
        self.at_limit = False
        self.fe = False
        self.holding = False
        self.out: list[tuple[int, bytes]] = []

    def reboot(self, now_ns: int) -> None:
        self.fw.inject(FaultMode.REBOOT, 0.0, now_ns)
        self._power_on(now_ns, float(self.cfg.sim.boot_time_s))

    def _reset_communication(self, now_ns: int) -> None:
        for index in [i for i in self.local.data_store if 0x1000 <= i < 0x2000 and i != 0x1018]:  # identity: fixed
            del self.local.data_store[index]
        self._values.clear()
        self.nmt = None
        self.boot_at_ns = max(self.boot_at_ns or 0, now_ns + _RESET_DELAY_NS)
        self.next_heartbeat_ns = None

    # ------------------------------------------------------------------ the object dictionary
    def get(self, index: int, sub: int = 0) -> int:
        """An object's value, decoded once and kept until it is written (the drive reads a dozen a physics step)."""
        key = (index, sub)
        value = self._values.get(key)
        if value is None:
            obj = self.local.object_dictionary[index]
            var = obj if isinstance(obj, ODVariable) else obj[sub]
            decoded = var.decode_raw(self.local.get_data(index, sub))
            assert isinstance(decoded, int)
            value = self._values[key] = decoded
        return value

    def put(self, index: int, value: int, sub: int = 0) -> None:
        obj = self.local.object_dictionary[index]
        var = obj if isinstance(obj, ODVariable) else obj[sub]
        self.local.data_store.setdefault(index, {})[sub] = var.encode_raw(value)
        self._values.pop((index, sub), None)

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        self._values.pop((index, subindex), None)  # stored by LocalNode after this callback
        code = self.faults.refuse.get((index, subindex))
        if code is not None:
            raise SdoAbortedError(code)
        if index == co.OD_MODES and struct.unpack("<b", data)[0] not in (co.Mode.PROFILE_POSITION, co.Mode.CYCLIC_SYNC_POSITION):
            raise SdoAbortedError(0x06090030)  # value range exceeded
        if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
            if self.nmt == co.NmtState.OPERATIONAL:
                raise SdoAbortedError(0x08000022)  # not in the present device state
            cob = self.get(index - 0x200, 1)
            if not cob & 0x80000000 and subindex != 0:
                raise SdoAbortedError(0x08000022)  # the PDO must be invalid while its mapping changes

    def sdo_request(self, data: bytes) -> None:
        """An SDO request, answered at once (into ``out``)."""
        if self.nmt is None or self.fw.faults.silent:
            return
        self.local.sdo.on_request(co.SDO_RX_BASE + self.node, bytearray(data), 0.0)
        for msg in self.outbox.sent:
            self.out.append((msg.arbitration_id, bytes(msg.data)))
        self.outbox.sent.clear()

    def _mapping(self, index: int) -> list[tuple[int, int, int]]:
        return [
            ((e >> 16) & 0xFFFF, (e >> 8) & 0xFF, e & 0xFF)
            for e in (self.get(index, k) for k in range(1, self.get(index, 0) + 1))
        ]

    def _pdo_valid(self, comm: int) -> bool:
        return self.nmt == co.NmtState.OPERATIONAL and not self.get(comm, 1) & 0x80000000

    # ------------------------------------------------------------------ frames in
    def handle(self, arbitration_id: int, data: bytes, now_ns: int, holding_force_n: float) -> None:
        if self.fw.faults.silent:
            return
        if arbitration_id == co.NMT_ID and len(data) == 2 and data[1] in (0, self.node):
            self._nmt(data[0], now_ns)
        elif arbitration_id == co.SYNC_ID:
            if self.nmt == co.NmtState.OPERATIONAL:
                if self.pending_rpdo is not None:
                    data, self.pending_rpdo = self.pending_rpdo, None
                    self._rpdo(data, now_ns, holding_force_n)
                self.tpdo_due = 1 <= self.get(0x1800, 2) <= 240 and self._pdo_valid(0x1800)
        elif arbitration_id == (self.get(0x1400, 1) & 0x7FF) and self._pdo_valid(0x1400):
            if self.get(0x1400, 2) <= 240:
                self.pending_rpdo = data  # synchronous: taken at the next SYNC
            else:
                self._rpdo(data, now_ns, holding_force_n)

    def _nmt(self, command: int, now_ns: int) -> None:
        if self.nmt is None:
            return  # booting
        if command == co.Nmt.RESET_COMMUNICATION:
            self._reset_communication(now_ns)
        elif command == co.Nmt.RESET_NODE:
            self.reboot(now_ns)
            self.boot_at_ns = now_ns + _RESET_DELAY_NS
        elif command == co.Nmt.START:
            self.nmt = co.NmtState.OPERATIONAL
            deadline_ms = self.get(0x1400, 5)  # the RPDO's event timer: the motor's command watchdog
            self.fw.params[ParamId.WATCHDOG_TIMEOUT_MS] = float(deadline_ms or self.cfg.sim.watchdog_timeout_ms)
        elif command == co.Nmt.STOP:
            self.nmt = co.NmtState.STOPPED
        elif command == co.Nmt.PRE_OPERATIONAL:
            self.nmt = co.NmtState.PRE_OPERATIONAL

    def _rpdo(self, data: bytes, now_ns: int, holding_force_n: float) -> None:
        offset = 0
        for index, sub, bits in self._mapping(0x1600):
            n = bits // 8
            if offset + n > len(data):
                self._emcy(0x8210, 0x10, fault=False)  # PDO not processed: length error
                return
            raw = data[offset : offset + n]
            offset += n
            var = self.local.object_dictionary[index]
            var = var if isinstance(var, ODVariable) else var[sub]
            self.local.data_store.setdefault(index, {})[sub] = raw
            self._values.pop((index, sub), None)
            if index == co.OD_CONTROLWORD:
                self._controlword(int(var.decode_raw(raw)), now_ns, holding_force_n)
        if self.state == co.State.OPERATION_ENABLED:
            self._target(self.get(co.OD_TARGET_POSITION), now_ns)

    def _controlword(self, cw: int, now_ns: int, holding_force_n: float) -> None:
        previous, self.controlword = self.controlword, cw
        s = self.state
        fw = self.fw
        if s in (co.State.FAULT, co.State.FAULT_REACTION):
            if cw & co.Cw.FAULT_RESET and not previous & co.Cw.FAULT_RESET:
                fw._control(Action.CLEAR_FAULT, 0, now_ns, holding_force_n)
                self.fe = False
                self.error_code = 0
                self.put(0x1001, 0)
                self.put(co.OD_ERROR_CODE, 0)
                self._emcy(0, 0, fault=False)
                self.state = co.State.SWITCH_ON_DISABLED
            return
        if s == co.State.NOT_READY:
            return
        new = s
        if not cw & 0x02:  # disable voltage
            new = co.State.SWITCH_ON_DISABLED
        elif not cw & 0x04:  # quick stop
            if s == co.State.OPERATION_ENABLED:
                new = co.State.QUICK_STOP_ACTIVE if self.get(co.OD_QUICK_STOP_OPTION) >= 5 else co.State.SWITCH_ON_DISABLED
            elif s != co.State.QUICK_STOP_ACTIVE:
                new = co.State.SWITCH_ON_DISABLED
        elif cw & 0x8F == co.Cw.SHUTDOWN:
            if s in (co.State.SWITCH_ON_DISABLED, co.State.SWITCHED_ON, co.State.OPERATION_ENABLED):
                new = co.State.READY
        elif cw & 0x8F == co.Cw.SWITCH_ON:
            if s in (co.State.READY, co.State.OPERATION_ENABLED):
                new = co.State.SWITCHED_ON
        elif cw & 0x8F == co.Cw.ENABLE_OPERATION and s in (co.State.SWITCHED_ON, co.State.QUICK_STOP_ACTIVE):
            new = co.State.OPERATION_ENABLED
        if new == s:
            return
        if new == co.State.OPERATION_ENABLED:
            if fw.state == FirmwareState.ESTOP:
                fw._control(Action.CLEAR_FAULT, 0, now_ns, holding_force_n)
            fw._control(Action.ENABLE, 0, now_ns, holding_force_n)
            self.target_mm = self.pp_target_mm = fw.reading_mm
            self.behind_since_ns = None
        elif new == co.State.QUICK_STOP_ACTIVE:
            fw._control(Action.ESTOP, 0, now_ns, holding_force_n)  # the brake: this drive's quick stop ramp
        elif s == co.State.OPERATION_ENABLED:
            fw._control(Action.DISABLE, 0, now_ns, holding_force_n)
        elif s == co.State.QUICK_STOP_ACTIVE:
            fw._control(Action.CLEAR_FAULT, 0, now_ns, holding_force_n)
        self.state = new

    def _target(self, position: int, now_ns: int) -> None:
        lo, hi = self.get(co.OD_SOFTWARE_LIMIT, 1), self.get(co.OD_SOFTWARE_LIMIT, 2)
        self.at_limit = not lo <= position <= hi
        position = min(max(position, lo), hi)
        length = self.scale.length_mm(position)
        mode = self.get(co.OD_MODES)
        if mode == co.Mode.CYCLIC_SYNC_POSITION:
            self.target_mm = length
            self.fw._target(length, 0, now_ns)
        elif mode == co.Mode.PROFILE_POSITION:
            bit4 = bool(self.controlword & co.CW_NEW_SET_POINT)
            if bit4 and not self.pp_ack:
                self.target_mm, self.pp_ack = length, True
            elif not bit4:
                self.pp_ack = False

    # ------------------------------------------------------------------ every physics step
    def tick(self, now_ns: int, dt_s: float, force_n: float) -> list[tuple[int, bytes]]:
        """After the plant's step: the boot, the drive's checks, and what it sends."""
        out, self.out = self.out, []
        fw = self.fw
        if self.boot_at_ns is not None and now_ns >= self.boot_at_ns and fw.state != FirmwareState.BOOT:
            self.boot_at_ns = None
            self.nmt = co.NmtState.PRE_OPERATIONAL
            if self.state == co.State.NOT_READY:
                self.state = co.State.SWITCH_ON_DISABLED
            out.append(co.heartbeat(self.node, co.NmtState.BOOT_UP))
            self.next_heartbeat_ns = now_ns
        if self.nmt is None:
            return [] if fw.faults.silent else out
        if self.state == co.State.OPERATION_ENABLED:
            self._check(now_ns, dt_s)
        holding = fw.state == FirmwareState.HOLDING
        if holding and not self.holding:
            self._emcy(0x8250, 0x11, fault=False)  # RPDO timeout: the motor holds where it is until the next target
        self.holding = holding
        if fw.state == FirmwareState.FAULT and self.state not in (co.State.FAULT, co.State.FAULT_REACTION):
            code = 0x7305 if fw.errors & ErrorFlag.SENSOR_FAULT else 0x7121
            self._enter_fault(code, 0x81)  # generic, manufacturer
        if self.state == co.State.FAULT_REACTION:
            self.state = co.State.FAULT
        out += self.out
        self.out = []
        hb_ms = self.get(0x1017)
        if hb_ms and self.next_heartbeat_ns is not None and now_ns >= self.next_heartbeat_ns:
            self.next_heartbeat_ns = now_ns + hb_ms * 1_000_000
            out.append(co.heartbeat(self.node, self.nmt))
        if self.tpdo_due:
            self.tpdo_due = False
            out.append(self._tpdo(force_n))
        return [] if fw.faults.silent else out

    def _check(self, now_ns: int, dt_s: float) -> None:
        """PP's profile toward its set-point; the following error (0x6065 window for 0x6066 ms, or injected)."""
        fw = self.fw
        if self.get(co.OD_MODES) == co.Mode.PROFILE_POSITION and self.target_mm is not None:
            v = self.get(co.OD_PROFILE_VELOCITY) / self.scale.increments_per_mm
            sp = self.pp_target_mm if self.pp_target_mm is not None else fw.reading_mm
            step = max(-v * dt_s, min(v * dt_s, self.target_mm - sp))
            self.pp_target_mm = sp + step
            fw._target(self.pp_target_mm, 0, now_ns)
        target = fw.target_mm
        window = self.get(co.OD_FOLLOWING_WINDOW) / self.scale.increments_per_mm
        if self.faults.following_error or (target == target and abs(target - fw.reading_mm) > window):
            if self.behind_since_ns is None:
                self.behind_since_ns = now_ns
            if self.faults.following_error or now_ns - self.behind_since_ns > self.get(co.OD_FOLLOWING_TIMEOUT) * 1_000_000:
                self.faults.following_error = False
                self.fe = True
                fw._fault(ErrorFlag.JAM)  # the motor stops: the brake
                self._enter_fault(0x8611, 0x21)
        else:
            self.behind_since_ns = None

    def _enter_fault(self, code: int, register: int) -> None:
        self.state = co.State.FAULT_REACTION
        self.error_code = code
        self._emcy(code, register, fault=True)

    def _emcy(self, code: int, register: int, fault: bool) -> None:
        if fault:
            self.put(0x1001, register)
            self.put(co.OD_ERROR_CODE, code)
        self.out.append(co.emcy(self.node, code, register))

    def statusword(self) -> int:
        sw = co.STATUSWORD_OF[self.state] | co.Sw.REMOTE
        if self.state in (co.State.OPERATION_ENABLED, co.State.QUICK_STOP_ACTIVE, co.State.SWITCHED_ON):
            sw |= co.Sw.VOLTAGE_ENABLED
        if self.state == co.State.OPERATION_ENABLED:
            if self.target_mm is not None and abs(self.target_mm - self.fw.reading_mm) < _TARGET_REACHED_MM:
                sw |= co.Sw.TARGET_REACHED
            mode = self.get(co.OD_MODES)
            if mode == co.Mode.CYCLIC_SYNC_POSITION or (mode == co.Mode.PROFILE_POSITION and self.pp_ack):
                sw |= co.Sw.SET_POINT_ACK  # CSP: the target is followed; PP: the set-point was taken
        if self.at_limit:
            sw |= co.Sw.INTERNAL_LIMIT
        if self.fe:
            sw |= co.Sw.FOLLOWING_ERROR
        return sw

    def _tpdo(self, force_n: float) -> tuple[int, bytes]:
        rated_n = self.get(co.OD_RATED_TORQUE) / 1000.0
        values = {
            co.OD_STATUSWORD: self.statusword(),
            co.OD_POSITION_ACTUAL: self.scale.position(self.fw.reading_mm),
            co.OD_TORQUE_ACTUAL: round(self.scale.direction * force_n * 1000.0 / rated_n) if rated_n else 0,
            co.OD_MODES_DISPLAY: self.get(co.OD_MODES),
            co.OD_ERROR_CODE: self.error_code,
        }
        data = b""
        for index, _sub, bits in self._mapping(0x1A00):
            value = values.get(index, 0)
            signed = index in (co.OD_POSITION_ACTUAL, co.OD_TORQUE_ACTUAL, co.OD_MODES_DISPLAY)
            if signed:
                value = max(-(1 << (bits - 1)), min((1 << (bits - 1)) - 1, value))
            data += struct.pack((_SIGNED if signed else _FORMATS)[bits], value)
        return self.get(0x1800, 1) & 0x7FF, data


class Cia402Simulator(Simulator):
    """The DBC simulator's plant, loads and motors, behind three CiA 402 drives (``drives``)."""

    def __init__(self, cfg: Config, node_ids: tuple[int, int, int] | None = None, start_ns: int = 0) -> None:
        super().__init__(cfg, None, node_ids, start_ns)
        c = cfg.actuators.cia402
        self.drives = [Cia402Drive(cfg, fw, eds_path(c.eds[fw.leg]), start_ns) for fw in self.nodes]
        self.drive_of = {d.node: d for d in self.drives}
        self._immediate: list[Frame] = []

    def is_feedback(self, arbitration_id: int) -> bool:
        """None here: a TPDO answers a SYNC, taken at the physics step of its arrival, and is never dropped."""
        return False

    def inject(self, node: int, mode: FaultMode, value: float = 0.0) -> None:
        if mode == FaultMode.REBOOT:
            self.drive_of[node].reboot(self.now_ns)
            return
        super().inject(node, mode, value)

    def delay_boot(self, node: int, seconds: float) -> None:
        """This drive's power-on takes ``seconds`` from now (a drive that boots late)."""
        d = self.drive_of[node]
        d.boot_at_ns = self.now_ns + round(seconds * NS_PER_S)

    def inject_following_error(self, node: int) -> None:
        self.drive_of[node].faults.following_error = True

    def receive(self, frame: Frame) -> None:
        """SDO requests are answered at once (``take_immediate``); the rest waits for the next physics step."""
        aid = frame.arbitration_id
        if aid & 0x780 == co.SDO_RX_BASE and (d := self.drive_of.get(aid & 0x7F)) is not None:
            d.sdo_request(frame.data)
            self._immediate += [Frame(a, data, timestamp_ns=self.now_ns) for a, data in d.out]
            d.out.clear()
            return
        self.inbox.append(frame)

    def acceptance_filters(self) -> list[tuple[int, int]] | None:
        """None: the drives' COB-IDs are configured over SDO at boot, so every frame is taken and judged."""
        return None

    def take_immediate(self) -> list[Frame]:
        out, self._immediate = self._immediate, []
        return out

    def _dispatch(self, frame: Frame) -> None:
        if frame.is_error_frame:
            self.error_frames += 1
            return
        if frame.is_extended_id:
            self.foreign_frames += 1
            return
        aid = frame.arbitration_id
        if 0 < aid < 0x80 and aid & 0x1F in (Command.SIM_LOAD, Command.SIM_FAULT):
            super()._dispatch(frame)  # the DBC's out-of-band SimLoad and SimFault: no CANopen object uses these ids
            return
        holding = self.plant.holding_forces_n()
        for d in self.drives:
            d.handle(frame.arbitration_id, frame.data, self.now_ns, float(holding[d.fw.leg]))

    def step(self) -> list[Frame]:
        """As the DBC simulator's, but a frame waits for the physics step of its arrival (``timestamp_ns``): a
        runner catching up after a stall applies each SYNC where it came, and its TPDO carries that step's time."""
        now = self.now_ns
        if self.inbox:
            end = now + self.step_ns  # a frame is applied in the step its arrival falls in
            due = [f for f in self.inbox if f.timestamp_ns < end]
            if len(due) == len(self.inbox):
                self.inbox = []
            else:
                self.inbox = [f for f in self.inbox if f.timestamp_ns >= end]
            for frame in due:
                self._dispatch(frame)
        if self._profile is not None:
            self._apply_profile()
        dt_s = self.step_ns / NS_PER_S
        plant = self.plant
        velocities = plant.leg_velocities_list_mms()
        plant.step([fw.command(now, velocities[fw.leg], dt_s) for fw in self.nodes])
        self.now_ns = now = now + self.step_ns
        legs_m, forces = plant._legs_m, plant._forces
        out = self.take_immediate()
        for d in self.drives:
            fw = d.fw
            fw.sense(now, legs_m[fw.leg] / 1e-3, dt_s)
            force = forces[fw.leg] + fw.force_bias_n
            if fw.force_noise_n:
                if not fw._force_noise:
                    fw._force_noise = self.rng.normal(0.0, fw.force_noise_n, 4096).tolist()
                force += fw._force_noise.pop()
            out += [Frame(aid, data, timestamp_ns=now) for aid, data in d.tick(now, dt_s, force)]
        return out
