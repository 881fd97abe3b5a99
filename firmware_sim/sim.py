"""Three actuator firmwares on one plant, speaking the DBC protocol. Pure: frames in, frames out, time as an argument."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from firmware_sim.firmware import ActuatorFirmware
from firmware_sim.inputs import SimInputs, ThrustProfile, parse_extra_load
from firmware_sim.plant import MAX_LOAD_N, ExtraLoads, ExtraLoadsError, Plant
from tvc.config import Config
from tvc.protocol.codec import (
    GROUP_NODE,
    Codec,
    CodecError,
    Command,
    FaultMode,
    Feedback,
    SimFault,
    SimLoad,
    SimLoadQuantity,
    split_id,
)
from tvc.units import NS_PER_S

_FRICTION_MODES = (FaultMode.COULOMB_FRICTION, FaultMode.VISCOUS_FRICTION)


@dataclass(frozen=True)
class Frame:
    """A CAN frame as the simulator sees it (no python-can here)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_error_frame: bool = False
    timestamp_ns: int = 0


class Simulator:
    def __init__(
        self, cfg: Config, codec: Codec | None = None, node_ids: tuple[int, int, int] | None = None, start_ns: int = 0
    ) -> None:
        self.cfg = cfg
        self.codec = codec or Codec.from_file()
        self.plant = Plant(cfg)
        self.rng = np.random.default_rng(cfg.sim.seed)
        ids = node_ids or cfg.can.node_ids
        self.nodes = [ActuatorFirmware(cfg, i, n, self.rng, start_ns) for i, n in enumerate(ids)]
        self.by_node = {fw.node: fw for fw in self.nodes}
        self.step_ns = round(NS_PER_S / cfg.sim.physics_rate_hz)
        self.now_ns = start_ns
        self.inbox: list[Frame] = []
        self.foreign_frames = 0
        self.error_frames = 0
        self.bad_sim_inputs = 0  # SimLoad / friction SimFault values the plant refused (negative friction, too large)
        self._profile: ThrustProfile | None = None
        self._profile_start_ns = 0
        self._schedule: list[tuple[int, str]] = []  # (at ns, extra-load item), in time order
        self.applied: list[tuple[int, str]] = []  # scheduled items laid on, (at ns on this clock, item), until taken
        for fw, L in zip(self.nodes, self.plant.legs_mm):
            fw.sense(start_ns, float(L), 0.0)

    def is_feedback(self, arbitration_id: int) -> bool:
        """A feedback frame (the runner drops those computed long ago, while it caught up after a stall)."""
        return split_id(arbitration_id)[1] == Command.FEEDBACK

    def inject(self, node: int, mode: FaultMode, value: float = 0.0) -> None:
        """Fault injection from the host side (what a SimFault frame does, without the bus). The friction modes
        act on the plant (this node's leg); NONE also removes them. A negative or non-finite friction raises
        ExtraLoadsError."""
        fw = self.by_node[node]
        if mode in _FRICTION_MODES or mode == FaultMode.NONE:
            e = self.plant.extra
            coulomb, viscous = list(e.coulomb_n), list(e.viscous_nsm)
            if mode != FaultMode.VISCOUS_FRICTION:
                coulomb[fw.leg] = value if mode == FaultMode.COULOMB_FRICTION else 0.0
            if mode != FaultMode.COULOMB_FRICTION:
                viscous[fw.leg] = value if mode == FaultMode.VISCOUS_FRICTION else 0.0
            self.set_extra_loads(
                replace(e, coulomb_n=(coulomb[0], coulomb[1], coulomb[2]), viscous_nsm=(viscous[0], viscous[1], viscous[2]))
            )
        if mode not in _FRICTION_MODES:
            fw.inject(mode, value, self.now_ns)

    def set_thrust(self, thrust_n: float) -> None:
        """The propeller's thrust, host side (what a SimLoad THRUST frame does); ends a running thrust profile."""
        self._profile = None
        self.plant.set_thrust(thrust_n)

    def apply_inputs(self, inputs: SimInputs) -> None:
        """Take ``--thrust`` and ``--extra-load``'s inputs, their times counted from now (the simulator's start)."""
        if inputs.thrust is not None:
            self.set_thrust_profile(inputs.thrust)
        if inputs.extra is not None:
            self.set_extra_loads(inputs.extra)
        if inputs.later:
            self.schedule_extra_loads(inputs.later)

    def set_thrust_profile(self, profile: ThrustProfile) -> None:
        """Thrust over time from now on (times relative to this call); a later set_thrust or SimLoad ends it."""
        self._profile = profile
        self._profile_start_ns = self.now_ns
        self._apply_profile()

    def set_extra_loads(self, extra: ExtraLoads) -> None:
        """A lateral load at the duct and friction on the legs, host side (``ExtraLoads()``: none)."""
        self.plant.set_extra_loads(extra)

    def schedule_extra_loads(self, items: tuple[tuple[float, str], ...]) -> None:
        """Extra-load items (``--extra-load`` text, without the onset) laid over the plant's loads ``onset`` s from now,
        in time order (issue 25's onsets); each is parsed now, so a bad one raises ExtraLoadsError here."""
        for _, item in items:
            parse_extra_load(item)
        timed = [(self.now_ns + round(onset_s * NS_PER_S), item) for onset_s, item in items]
        self._schedule = sorted([*self._schedule, *timed], key=lambda x: x[0])

    def _apply_schedule(self) -> None:
        while self._schedule and self._schedule[0][0] <= self.now_ns:
            at_ns, item = self._schedule.pop(0)
            self.set_extra_loads(parse_extra_load(item, self.plant.extra))
            self.applied.append((at_ns, item))

    def set_load(self, load: SimLoad) -> None:
        """What a SimLoad frame does: the thrust, or one component of the lateral load at the duct. ExtraLoadsError
        for a value beyond MAX_LOAD_N."""
        if load.quantity == SimLoadQuantity.THRUST:
            if abs(load.value_n) > MAX_LOAD_N:
                raise ExtraLoadsError(f"thrust: at most {MAX_LOAD_N:g} N in magnitude, got {load.value_n:g}")
            self.set_thrust(load.value_n)
            return
        fi, fj = self.plant.extra.lateral_n
        lateral = (load.value_n, fj) if load.quantity == SimLoadQuantity.LATERAL_I else (fi, load.value_n)
        self.set_extra_loads(replace(self.plant.extra, lateral_n=lateral))

    def _apply_profile(self) -> None:
        assert self._profile is not None
        thrust_n = self._profile.thrust_at((self.now_ns - self._profile_start_ns) / NS_PER_S)
        if thrust_n is not None and thrust_n != self.plant.thrust_n:
            self.plant.set_thrust(thrust_n)

    def receive(self, frame: Frame) -> None:
        self.inbox.append(frame)

    def _dispatch(self, frame: Frame) -> None:
        if frame.is_error_frame:
            self.error_frames += 1
            return
        node, _ = split_id(frame.arbitration_id)
        targets = self.nodes if node == GROUP_NODE else [self.by_node[node]] if node in self.by_node else []
        if not targets or frame.is_extended_id:
            self.foreign_frames += 1
            return
        try:
            msg = self.codec.decode(frame.arbitration_id, frame.data, frame.is_extended_id)
        except CodecError as exc:
            for fw in targets:
                fw.bad_frame(exc.reason)
            return
        if isinstance(msg, (SimLoad, SimFault)):  # out of band: heard even by a "silent" node
            try:
                if isinstance(msg, SimLoad):
                    self.set_load(msg)
                else:
                    self.inject(msg.node, msg.mode, msg.value)
            except ExtraLoadsError:
                self.bad_sim_inputs += 1
            return
        holding = self.plant.holding_forces_n()
        for fw in targets:
            fw.handle(msg, self.now_ns, float(holding[fw.leg]))

    def advance(self, until_ns: int) -> list[Frame]:
        """Run physics steps up to ``until_ns``; the frames the actuators sent, stamped with their time."""
        out: list[Frame] = []
        while self.now_ns + self.step_ns <= until_ns:
            out.extend(self.step())
        return out

    def step(self) -> list[Frame]:
        inbox, self.inbox = self.inbox, []
        for frame in inbox:
            self._dispatch(frame)
        if self._profile is not None:
            self._apply_profile()
        if self._schedule:
            self._apply_schedule()
        dt_s = self.step_ns / NS_PER_S
        plant = self.plant
        velocities = plant.leg_velocities_list_mms()
        now = self.now_ns
        plant.step([fw.command(now, velocities[fw.leg], dt_s) for fw in self.nodes])
        self.now_ns = now = now + self.step_ns
        legs_m, forces, ends = plant._legs_m, plant._forces, plant.at_end_stop
        velocities = plant.leg_velocities_list_mms()
        out: list[Frame] = []
        for fw in self.nodes:
            leg = fw.leg
            fw.sense(now, legs_m[leg] / 1e-3, dt_s)
            for msg in fw.outgoing(now, velocities[leg], forces[leg], ends[leg]):
                arbitration_id, data = self.codec.encode(msg)
                p = fw.faults.corrupt_probability
                if p > 0.0 and self.rng.random() < p:
                    data = self._corrupt(msg, data)
                out.append(Frame(arbitration_id, data, timestamp_ns=now))
        return out

    def _corrupt(self, msg: object, data: bytes) -> bytes:
        """A damaged frame: truncated, or a feedback whose counter does not match any command."""
        if isinstance(msg, Feedback) and self.rng.random() < 0.5:
            return data[:7] + bytes([(data[7] & 0x0F) | (((data[7] >> 4) + 7) & 0x0F) << 4])
        return data[: max(0, len(data) - 1 - int(self.rng.integers(0, 3)))]
